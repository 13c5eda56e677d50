"""``relief bench stereo`` command line: which datasets, presets and split to run.
"""


from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from capture_client.stereo.bench.datasets import (
    ALL_GROUPS,
    GROUPS,
    SCENE_DEFAULT,
    SPLITS,
    Frame,
    _scene_path,
    look_frames,
    realtex_frames,
    walk_split,
    walking_frames,
    whole_frames,
)
from capture_client.stereo.bench.methods import make_methods
from capture_client.stereo.bench.report import plot, run_dataset, summarise, targets
from common.bench import bench_parser, format_table, write_report
from common.errors import ConfigError


# ---------------------------------------------------------------------------- CLI
@dataclass
class _Dataset:
    name: str
    n_frames: int
    make: Callable[[], list[Frame]]
    roi: bool


def _presets(arg: str) -> list[str]:
    from capture_client.stereo import DEFAULT_PRESET, PRESETS
    if arg == "default":
        return [DEFAULT_PRESET]
    if arg == "all":
        return [DEFAULT_PRESET] + [p for p in PRESETS if p != DEFAULT_PRESET]
    names = [p.strip() for p in arg.split(",") if p.strip()]
    bad = [p for p in names if p not in PRESETS]
    if bad or not names:
        raise ConfigError(f"unknown stereo preset {bad[0] if bad else arg!r}", key="--presets",
                          hint=f"use default, all or some of {', '.join(PRESETS)}")
    return names


def build_datasets(args: argparse.Namespace, scene: Any) -> list[_Dataset]:
    looks, seeds, known = walk_split(args.split)
    quick = bool(args.quick)
    n720 = args.frames or (1 if quick else 8)
    n256 = args.frames or (2 if quick else 8)
    want = set(args.datasets.split(",")) if args.datasets else set(GROUPS)
    out: list[_Dataset] = []
    for tag, size, n in (("walk720", (720, 576), n720), ("walk256", (256, 256), n256)):
        if tag not in want:
            continue
        for look in looks:
            out.append(_Dataset(f"{tag}_{look}", n, lambda size=size, n=n, look=look:
                                look_frames(scene, size, n, look if known else None, seeds,
                                            args.camera),
                                True))
    if "frame720" in want:
        for look in looks:
            out.append(_Dataset(f"frame720_{look}", n720, lambda n=n720, look=look: whole_frames(
                look_frames(scene, (720, 576), n, look if known else None, seeds, args.camera)),
                False))
    if "realtex" in want:
        from common.synthetic.realtex import EVAL_SEEDS, TUNE_SEEDS
        n_rt = 2 if quick else len(EVAL_SEEDS if args.split == "eval" else TUNE_SEEDS)
        cache: dict[str, list[tuple[str, Frame]]] = {}

        def realtex(i: int) -> list[Frame]:
            if "all" not in cache:
                cache["all"] = realtex_frames(args.split, (720, 576), n_rt)
            return [cache["all"][i][1]]
        from common.synthetic.realtex import EVAL_PHOTOS, TUNE_PHOTOS
        photos = EVAL_PHOTOS if args.split == "eval" else TUNE_PHOTOS
        for i in range(n_rt):
            out.append(_Dataset(f"realtex_{photos[i]}", 1, lambda i=i: realtex(i), False))
    if "hard" in want and not args.no_hard_cases:
        from common.synthetic import HARD_CASES
        face = scene.pairs[0].face
        n_hard = 1 if quick else 2
        for case in HARD_CASES:
            out.append(_Dataset(f"hard_{case}", n_hard, lambda case=case: list(walking_frames(
                scene, face, (256, 256), n_hard, hard_case=case, seed=seeds[0])), True))
    return out


def main(argv: Sequence[str]) -> int:
    from tqdm import tqdm

    from common.scene import load_scene

    ap = bench_parser("stereo", __doc__, plot="speed against error", quick="few frames, about "
                      "a minute", repeat="timed runs per frame (default 3, quick 2)",
                      frames="frames per walker dataset (default 8)")
    ap.add_argument("--scene", help=f"scene TOML (default {SCENE_DEFAULT})")
    ap.add_argument("--split", choices=SPLITS, default="eval",
                    help="seeds, looks and photographs: eval (default; what tuning never "
                    "saw) or tune (for choosing presets)")
    ap.add_argument("--presets", default="default",
                    help="'default' (the default preset), 'all', or a comma list")
    ap.add_argument("--datasets", help=f"comma list of groups to run ({','.join(ALL_GROUPS)}; "
                    f"default {','.join(GROUPS)})")
    ap.add_argument("--camera", help="camera model of the walker looks (common.synthetic."
                    "dvcamera: ideal, dv, dv_progressive; default: the generator's, dv)")
    ap.add_argument("--no-hard-cases", action="store_true")
    args = ap.parse_args(list(argv))
    if args.datasets:
        bad = sorted(set(args.datasets.split(",")) - set(ALL_GROUPS))
        if bad:
            raise ConfigError(f"unknown dataset group {bad[0]!r}", key="--datasets",
                              hint=f"use some of {', '.join(ALL_GROUPS)}")

    presets = _presets(args.presets)
    scene = load_scene(_scene_path(args.scene))
    repeats = args.repeat or (2 if args.quick else 3)
    datasets = build_datasets(args, scene)
    records: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    with tqdm(total=sum(d.n_frames for d in datasets), desc="bench stereo", unit="frame",
              file=sys.stderr) as bar:
        for ds in datasets:
            bar.set_postfix_str(ds.name)
            frames = ds.make()
            methods = make_methods(presets, ds.roi)
            try:
                recs = run_dataset(ds.name, frames, methods, repeats, bar)
            finally:
                for m in methods:
                    m.close()
            for r in recs:
                r["split"] = args.split
            records += recs
    cols = ["dataset", "method", "preset", "width", "height", "ms_median", "fps", "bad1",
            "bad2", "mae_px", "missing_pct", "bad2_all", "ms_ratio_vs_sgbm"]
    print(format_table(records, cols))
    summary = summarise(records)
    print()
    print(format_table(summary, ["group", "method", "preset", "ms_median", "fps", "bad2",
                                 "missing_pct", "mae_px", "ms_ratio_vs_sgbm"]))
    goals = targets(records, presets[0])
    if goals:
        print()
        print(format_table(goals, ["target", "bad2", "peer_bad2", "ms", "peer_ms",
                                   "meets_target"]))
    looks, _seeds, known = walk_split(args.split)
    write_report(args.json, records, bench="stereo", quick=bool(args.quick), split=args.split,
                 looks=list(looks), looks_module=known, camera=args.camera or "default",
                 presets=presets, repeats=repeats,
                 summary=summary, targets=goals, seconds=time.perf_counter() - t_start)
    if args.plot:
        plot(records, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
