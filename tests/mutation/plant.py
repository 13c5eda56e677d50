"""Planted regressions: does each module's test folder fail when its module breaks?

A mutation check of our own, kept small on purpose: each entry of ``MUTANTS`` is one
regression a user would feel (a lost SGM sweep, twice the pairing slop, an upside-down
texture, a loss that goes uncounted), written as one exact text substitution in one
product file, with the tests that should catch it. The script copies the repository to a
scratch folder (never touching the working tree: others edit it meanwhile), runs each
area's tests once unmutated (tests that fail there are left out and reported), then plants
each mutant in turn, runs that area's tests with ``-x`` and puts the file back. A mutant
whose text is no longer in its file is reported as stale (and one whose planted file does
not compile as invalid), so the table keeps up with the code. The score of an area is
killed / (killed + survived).

    .venv/bin/python tests/mutation/plant.py [--only AREA,...] [--tests-from REV]
                                             [--json OUT.json] [--list]

``--tests-from REV`` runs the current product code against the tests of an older commit
(the score before a change of tests). It does not run in CI: a full run takes about 11
minutes on 2 busy cores.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Mutant:
    """``old`` (exactly once in ``path``) replaced by ``new``: regression ``what``."""

    id: str
    area: str
    path: str
    what: str
    old: str
    new: str


#: the tests each area's mutants run against (its package's test folders)
AREA_TESTS: dict[str, tuple[str, ...]] = {
    "export": ("tests/common/export", "tests/render_server/test_foxglove_live.py"),
    "pairing": ("tests/capture_client/test_sync.py", "tests/capture_client/test_pairing_slop.py"),
    "codecs": ("tests/common/test_codecs.py", "tests/common/test_wire.py",
               "tests/reliability/test_fuzz_inputs.py"),
    "stereo": ("tests/capture_client/stereo",),
    "losses": ("tests/common/test_losses.py", "tests/render_server/test_server_losses.py",
               "tests/common/test_e2e_bench.py", "tests/integration/test_demo_gate.py"),
    "render": ("tests/render_server/render", "tests/render_server/test_bench.py"),
    "relief": ("tests/reliability/test_hard_cases_e2e.py", "tests/common/test_geometry.py"),
}

_FOX = "common/export/foxglove_messages.py"
_PAIR = "capture_client/sync/pairing.py"
_COD = "common/protocol/codecs.py"
_SGM = "capture_client/stereo/sgm.py"
_POST = "capture_client/stereo/postprocess.py"
_LOSS = "common/losses.py"
_STATS = "render_server/stats.py"
_REN = "render_server/render/renderer.py"

MUTANTS: tuple[Mutant, ...] = (
    # ---- export: the files a user opens in other tools
    Mutant("E1", "export", _FOX, "MCAP / live-view depth images all zero",
           "mm = depth_image_mm(view.points, w, h)\n",
           "mm = depth_image_mm(view.points, w, h) * 0\n"),
    Mutant("E2", "export", _FOX, "/tf camera rotation not transposed",
           "Rotation.from_matrix(cam.R.T)", "Rotation.from_matrix(cam.R)"),
    Mutant("E3", "export", "common/export/glb.py", "GLB texture upside down (V not flipped)",
           "1.0 - (px[:, 1] - y0 + 0.5) / max(ch, 1)", "(px[:, 1] - y0 + 0.5) / max(ch, 1)"),
    Mutant("E4", "export", "common/export/ply.py", "PLY colours written BGR",
           "colors_rgb[:, 0], colors_rgb[:, 1], colors_rgb[:, 2]",
           "colors_rgb[:, 2], colors_rgb[:, 1], colors_rgb[:, 0]"),
    Mutant("E5", "export", _FOX, "camera calibration K transposed",
           "K=[float(v) for v in K.reshape(-1)]", "K=[float(v) for v in K.T.reshape(-1)]"),
    Mutant("E6", "export", _FOX, "/tf camera centre's y negated",
           "y=float(c[1]),", "y=float(-c[1]),"),
    Mutant("E7", "export", "common/points.py", "depth images in cm, not mm",
           "points.depth_m.astype(np.float64) * 1000.0",
           "points.depth_m.astype(np.float64) * 100.0"),
    # ---- pairing: frames of different instants never pair, every frame counted
    Mutant("P1", "pairing", _PAIR, "free mode accepts twice the slop",
           "if abs(dt) > self.slop_ns:", "if abs(dt) > 2 * self.slop_ns:"),
    Mutant("P2", "pairing", _PAIR, "hardware time check refuses a skew of exactly the slop",
           "frame.timestamp_ns) <= self._check_ns():", "frame.timestamp_ns) < self._check_ns():"),
    Mutant("P3", "pairing", _PAIR, "software frames allowed only one slop apart (not two)",
           "(2 if self.mode is SyncMode.SOFTWARE else 1)",
           "(1 if self.mode is SyncMode.SOFTWARE else 1)"),
    Mutant("P4", "pairing", _PAIR, "skew reported with the wrong sign",
           "skew = right.timestamp_ns - left.timestamp_ns",
           "skew = left.timestamp_ns - right.timestamp_ns"),
    Mutant("P5", "pairing", _PAIR, "frames older than a pair dropped without being counted",
           "                del buf[k]\n                self._unpaired[s] += 1\n",
           "                del buf[k]\n"),
    Mutant("P6", "pairing", _PAIR, "hardware counter realignment in the wrong direction",
           "shift = (their_key - key) if side == \"left\" else (key - their_key)",
           "shift = (key - their_key) if side == \"left\" else (their_key - key)"),
    Mutant("P7", "pairing", _PAIR, "free mode pairs before it is sure of the best match",
           "return len(gaps) >= 2 and 2 * dt_abs < min(gaps)",
           "return len(gaps) >= 1"),
    # ---- codecs: depth and silhouette survive the wire
    Mutant("C1", "codecs", _COD, "valid height 0 quantised to the invalid code 0",
           "np.clip(np.where(valid, h, 0.0), 0.0, 1.0) * steps + 1.0",
           "np.clip(np.where(valid, h, 0.0), 0.0, 1.0) * steps"),
    Mutant("C2", "codecs", _COD, "height decoded one code high",
           "h = (codes.astype(np.float32) - 1.0) / np.float32(steps)",
           "h = codes.astype(np.float32) / np.float32(steps)"),
    Mutant("C3", "codecs", _COD, "negative depth residuals decoded as positive",
           "return (z >> 1) ^ (-(z & 1).view(np.int16)).view(np.uint16)", "return z >> 1"),
    Mutant("C4", "codecs", _COD, "a reduced depth block takes its farthest sample",
           "        np.maximum(top, v, out=top)", "        np.minimum(top, v, out=top)"),
    Mutant("C5", "codecs", _COD, "reduced silhouette needs more than half its block",
           "return count >= (reduction * reduction + 1) // 2",
           "return count > (reduction * reduction + 1) // 2"),
    Mutant("C6", "codecs", "common/protocol/rvl.py", "RVL decoder stops checking run overruns",
           "if pos + valid > expected or i + 2 + valid > nsym:", "if False:"),
    Mutant("C7", "codecs", "common/protocol/rvl.py", "RVL values zigzag-encoded off by one",
           "zz = np.where(delta >= 0, 2 * delta, -2 * delta - 1)",
           "zz = np.where(delta >= 0, 2 * delta, -2 * delta + 1)"),
    # ---- stereo core, its Python parts
    Mutant("S1", "stereo", _SGM, "one of the two SGM path sweeps lost",
           "        [(0, 0), (1, 1)])\n", "        [(0, 0)])\n    vols[1].fill(0)\n"),
    Mutant("S2", "stereo", _SGM, "a padding disparity candidate kept as an estimate",
           "    disp[disp > dmax + 0.5] = np.nan", "    pass"),
    Mutant("S3", "stereo", _SGM, "winners at the range's ends counted as sure",
           "        sure &= (disp > dmin + 0.5) & (disp < dmax - 0.5)\n", "        pass\n"),
    Mutant("S4", "stereo", _SGM, "occlusion fill off",
           "    if p.fill:\n", "    if False:\n"),
    Mutant("S5", "stereo", _SGM, "half-resolution disparity not scaled back up",
           "d2 = res.disparity * np.float32(2.0)", "d2 = res.disparity * np.float32(1.0)"),
    Mutant("S6", "stereo", _SGM, "half-resolution range rounded inwards",
           "lo, hi = int(np.floor(dmin / 2)), int(np.ceil(dmax / 2))",
           "lo, hi = int(np.ceil(dmin / 2)), int(np.floor(dmax / 2))"),
    Mutant("S7", "stereo", _POST, "spike removal only catches spikes above the surface",
           "spike = valid & ((c > hi + t) | ((lo >= 0) & (c < lo - t)))",
           "spike = valid & (c > hi + t)"),
    Mutant("S8", "stereo", _POST, "depth kept outside the silhouette",
           "        out[~as_silhouette(silhouette, out.shape)] = np.nan"
           "  # type: ignore[operator]\n",
           "        pass\n"),
    Mutant("S9", "stereo", "capture_client/stereo/interlace.py",
           "an interlaced frame never recognised (its half-resolution match as a progressive one)",
           "    return comb_ratio(grey, roi) > COMB_RATIO\n", "    return False\n"),
    Mutant("S10", "stereo", "capture_client/stereo/edge_layers.py",
           "the edge step decides plain windows too (the blue screen: noise picks surfaces)",
           "    if min_texture > 0:\n", "    if False:\n"),
    Mutant("S11", "stereo", "capture_client/stereo/matcher.py",
           "a misaligned pair's first frame matched two or three times (row profiles unused)",
           "            if prior is not None and abs(prior) >= CONFIRM_ROWS:\n",
           "            if False:\n"),
    # ---- loss counting: every loss counted at its place, drops their sum
    Mutant("L1", "losses", _LOSS, "losses summed over several parts keep only the last",
           "out[place] += int(n)", "out[place] = int(n)"),
    Mutant("L2", "losses", _LOSS, "frames lost upstream with no counters vanish",
           "return {\"camera\": lost}", "return {}"),
    Mutant("L3", "losses", _LOSS, "shared-out losses rounded down (total not exact)",
           "reverse=True)[:short]:", "reverse=True)[:0]:"),
    Mutant("L4", "losses", _LOSS, "the server's unnamed losses not reported",
           "for k in (\"late\", \"superseded\", \"skipped\", \"other\")}",
           "for k in (\"late\", \"superseded\", \"skipped\")}"),
    Mutant("L5", "losses", _STATS, "every unnamed server loss called 'after the end'",
           "after_end = min(rest, tail)", "after_end = rest"),
    Mutant("L6", "losses", _STATS, "upstream gaps one short",
           "s.run_last_trigger - s.run_first_trigger + 1 - s.run_received",
           "s.run_last_trigger - s.run_first_trigger - s.run_received"),
    Mutant("L7", "losses", _STATS, "frames before the start gate not counted as such",
           "                s.before_start += 1\n", "                pass\n"),
    # ---- relief renderer
    Mutant("R1", "render", _REN, "the renderer no longer carves with every face",
           "        if not self.config.march_all_faces:\n", "        if True:\n"),
    Mutant("R2", "render", _REN, "faces behind the view treated as facing it",
           "self._set(prog, \"u_n_facing\", n_facing)", "self._set(prog, \"u_n_facing\", n)"),
    Mutant("R3", "render", _REN, "carve margin not passed to the shader",
           "self._set(prog, \"u_carve_margin\", float(cfg.carve_margin))",
           "self._set(prog, \"u_carve_margin\", 0.0)"),
    Mutant("R4", "render", _REN, "grazing fade starts at the wrong angle",
           "math.cos(math.radians(cfg.fade_full_deg))",
           "math.cos(math.radians(cfg.fade_zero_deg - 1.0))"),
    # ---- relief height: disparity to the face's height, as the client streams it
    Mutant("H1", "relief", "capture_client/relief.py",
           "relief heights half a pixel of disparity off (principal points)",
           "self.offset = np.float32(rig.disparity_offset_px)",
           "self.offset = np.float32(rig.disparity_offset_px + 0.5)"),
    Mutant("H2", "relief", "capture_client/relief.py", "relief heights over half the box depth",
           "self.beta = cam.focal_px * rig.baseline_m / (2 * e)",
           "self.beta = cam.focal_px * rig.baseline_m / e"),
)


@dataclass
class Outcome:
    id: str
    area: str
    what: str
    result: str                 # killed, survived, stale, invalid, timeout
    caught_by: str = ""
    seconds: float = 0.0


@dataclass
class AreaBaseline:
    ok: bool
    seconds: float
    deselected: list[str] = field(default_factory=list)
    note: str = ""


# ---------------------------------------------------------------------------- the copy
def _git(*args: str, cwd: Path = ROOT) -> bytes:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True).stdout


def make_copy(dest: Path, tests_from: str | None) -> None:
    """The working tree's files (tracked and untracked, not ignored) into ``dest``; with
    ``tests_from`` its tests/ folder is that commit's."""
    names = [n for n in _git("ls-files", "-co", "--exclude-standard", "-z").decode().split("\0")
             if n and (ROOT / n).is_file()]
    for name in names:
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, target)
    # numba's on-disk cache of the stereo kernels (keyed by the sources' stamps, kept by
    # copy2): saves compiling them again in the copy
    for cache in ROOT.glob("capture_client/**/__pycache__/*.nb[ic]"):
        target = dest / cache.relative_to(ROOT)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(cache, target)
    if tests_from:
        shutil.rmtree(dest / "tests")
        archive = _git("archive", "--format=tar", tests_from, "tests")
        subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def _env(copy: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(copy)
    env["PYTHONDONTWRITEBYTECODE"] = "1"   # a planted file and its restore share no .pyc
    return env


def check_imports(copy: Path) -> None:
    """The copy's packages are the ones imported there (not the working tree's, which the
    virtual environment installs in editable mode)."""
    code = ("import capture_client, common, render_server; "
            "print(capture_client.__file__, common.__file__, render_server.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=copy, env=_env(copy), check=True,
                         capture_output=True, text=True).stdout.split()
    stray = [p for p in out if not Path(p).resolve().is_relative_to(copy.resolve())]
    if stray:
        raise SystemExit(f"plant.py: the copy imports {stray[0]}, not its own packages: "
                         f"run with the project's .venv/bin/python")


# ---------------------------------------------------------------------------- running
_FAILED = re.compile(r"^(?:FAILED|ERROR) (\S+)", re.M)


def _leave_out(ids: list[str]) -> list[str]:
    # a test id is deselected; a module that fails to import is not collected at all
    return [f"--deselect={i}" if "::" in i else f"--ignore={i}" for i in ids]


def run_tests(copy: Path, paths: list[str], deselect: list[str], timeout_s: float,
              first_failure: bool) -> tuple[int | None, str, float]:
    """(exit status or None on timeout, first failing test id, seconds)."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfE",
           "--timeout", "300", *paths, *_leave_out(deselect)]
    if first_failure:
        cmd.insert(3, "-x")
    t0 = time.monotonic()
    try:
        done = subprocess.run(cmd, cwd=copy, env=_env(copy), capture_output=True, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None, "", time.monotonic() - t0
    failed = _FAILED.findall(done.stdout)
    return done.returncode, (failed[0] if failed else ""), time.monotonic() - t0


def baseline(copy: Path, area: str) -> tuple[list[str], AreaBaseline]:
    paths = [p for p in AREA_TESTS[area] if (copy / p).exists()]
    if not paths:
        return paths, AreaBaseline(False, 0.0, note="none of its tests exist")
    rc, _, secs = run_tests(copy, paths, [], 900, first_failure=False)
    if rc is None:
        return paths, AreaBaseline(False, secs, note="unmutated run timed out")
    if rc == 0:
        return paths, AreaBaseline(True, secs)
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfE", *paths]
    out = subprocess.run(cmd, cwd=copy, env=_env(copy), capture_output=True, text=True).stdout
    failing = _FAILED.findall(out)
    if not failing:
        return paths, AreaBaseline(False, secs, note=f"unmutated run exits {rc}")
    return paths, AreaBaseline(True, secs, deselected=failing,
                               note=f"{len(failing)} tests fail unmutated: left out")


def plant(copy: Path, m: Mutant, paths: list[str], base: AreaBaseline) -> Outcome:
    target = copy / m.path
    original = target.read_text(encoding="utf-8")
    if original.count(m.old) != 1:
        return Outcome(m.id, m.area, m.what, "stale",
                       f"text found {original.count(m.old)} times in {m.path}")
    planted = original.replace(m.old, m.new)
    try:
        compile(planted, m.path, "exec")
    except SyntaxError as exc:
        return Outcome(m.id, m.area, m.what, "invalid", f"does not compile: {exc.msg}")
    target.write_text(planted, encoding="utf-8")
    try:
        rc, caught, secs = run_tests(copy, paths, base.deselected,
                                     max(120.0, 3.0 * base.seconds), first_failure=True)
    finally:
        target.write_text(original, encoding="utf-8")
    if rc is None:
        return Outcome(m.id, m.area, m.what, "timeout", "", secs)
    return Outcome(m.id, m.area, m.what, "survived" if rc == 0 else "killed",
                   caught if rc != 0 else "", secs)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help=f"comma list of areas ({', '.join(AREA_TESTS)})")
    ap.add_argument("--mutant", action="append", default=[], help="run only this id (repeat)")
    ap.add_argument("--tests-from", metavar="REV", help="the tests of commit REV")
    ap.add_argument("--json", type=Path, help="write the outcomes here")
    ap.add_argument("--list", action="store_true", help="list the mutants and stop")
    args = ap.parse_args(argv)
    areas = list(AREA_TESTS) if not args.only else args.only.split(",")
    unknown = sorted(set(areas) - set(AREA_TESTS))
    if unknown:
        ap.error(f"unknown area {unknown[0]!r}: use some of {', '.join(AREA_TESTS)}")
    chosen = [m for m in MUTANTS if m.area in areas and (not args.mutant or m.id in args.mutant)]
    if args.list:
        for m in chosen:
            print(f"{m.id:4s} {m.area:8s} {m.path:40s} {m.what}")
        return 0
    # a stopped run still removes its scratch copy
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    outcomes: list[Outcome] = []
    bases: dict[str, AreaBaseline] = {}
    with tempfile.TemporaryDirectory(prefix="relief-plant-") as tmp:
        copy = Path(tmp) / "tree"
        make_copy(copy, args.tests_from)
        check_imports(copy)
        for area in areas:
            todo = [m for m in chosen if m.area == area]
            if not todo:
                continue
            paths, base = baseline(copy, area)
            bases[area] = base
            print(f"[{area}] unmutated: {'ok' if base.ok else 'NOT SCORED'} "
                  f"({base.seconds:.0f} s){'; ' + base.note if base.note else ''}", flush=True)
            if not base.ok:
                continue
            for m in todo:
                o = plant(copy, m, paths, base)
                outcomes.append(o)
                print(f"  {o.id:4s} {o.result:8s} {o.seconds:5.0f} s  {o.what}"
                      f"{'  <- ' + o.caught_by if o.caught_by else ''}", flush=True)
    print(f"\n{'area':8s} {'killed':>6s} {'survived':>8s} {'not run':>7s} {'score':>6s}")
    for area in bases:
        mine = [o for o in outcomes if o.area == area]
        k = sum(o.result in ("killed", "timeout") for o in mine)
        s = sum(o.result == "survived" for o in mine)
        st = sum(o.result in ("stale", "invalid") for o in mine)
        score = f"{100.0 * k / (k + s):.0f} %" if k + s else "-"
        print(f"{area:8s} {k:6d} {s:8d} {st:7d} {score:>6s}")
    if args.json:
        args.json.write_text(json.dumps({"tests_from": args.tests_from,
                                         "areas": {a: asdict(b) for a, b in bases.items()},
                                         "mutants": [asdict(o) for o in outcomes]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
