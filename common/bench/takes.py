"""Takes for the benches: one recording per pair, made by ``relief record`` as a process.

A bench that scores what the product streams goes through the product's contract, not its
internals: ``relief record`` runs the real client chain (``depth="estimated"``: raw camera
frames, rectify, matte, stereo, post-processing, relief, encode) or writes the scene's exact
relief (``depth="gt"``), one process per pair and one pair after another, as each studio
pair has its own PC. The recordings are read back with ``common.protocol.tracks``. A folder
of recordings is kept between runs while its key is unchanged (the scene's geometry and
rate, the record arguments and the git commit), so a rerun of the same code reuses it; the
output of each process is kept in ``logs/<pair>.log`` beside the recordings. Any other
``relief`` command a bench needs as a process (``relief calibrate studio``) goes through
:func:`run_relief` alike.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from common.bench.records import git_commit
from common.errors import ReliefError
from common.scene import load_scene


def run_relief(args: Sequence[str], log_path: Path, *, timeout_s: float, what: str) -> None:
    """``relief ARGS`` as a process of this interpreter, its output (stdout and stderr) in
    ``log_path``; raises :class:`ReliefError` naming ``what`` and the log, with the log's
    tail, when it exits non-zero or runs past ``timeout_s``."""
    command = [sys.executable, "-m", "common.app.cli", *args]
    with open(log_path, "wb") as log:
        try:
            rc = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, check=False,
                                timeout=timeout_s).returncode
        except subprocess.TimeoutExpired:
            rc = None
    if rc != 0:
        status = f"exit {rc}" if rc is not None else f"still running after {timeout_s:g} s"
        tail = log_path.read_text(errors="replace").strip()[-1500:]
        raise ReliefError(f"{what} failed ({status}); its log is {log_path}:\n{tail}")


def record_args(*, frames: int, depth: str, size: tuple[int, int] | None = None,
                preset: str | None = None, synthetic_frames: int | None = None
                ) -> list[str]:
    """The ``relief record`` arguments of one take, every pair alike (scene, pair, output
    and the synthetic-frame cache apart)."""
    if depth not in ("estimated", "gt"):
        raise ReliefError(f"a bench take's depth is 'estimated' or 'gt', not {depth!r}")
    args = ["--frames", str(frames), "--depth", depth]
    if size is not None:
        args += ["--size", f"{size[0]}x{size[1]}"]
    if synthetic_frames is not None:
        args += ["--synthetic-frames", str(synthetic_frames)]
    if preset:
        args += ["--preset", preset]
    return args


def record_pairs(scene_path: Path, faces: Sequence[str], folder: Path, *, frames: int,
                 depth: str = "estimated", size: tuple[int, int] | None = None,
                 preset: str | None = None, synthetic_frames: int | None = None,
                 cache_dir: Path | None = None, progress: bool = True,
                 timeout_s: float | None = None) -> list[Path]:
    """``folder/<pair>.relrec`` for each of ``faces`` of the scene at ``scene_path``, made by
    ``relief record`` (``frames`` frames, ``depth`` ``estimated`` or ``gt``, optionally at
    ``size`` (W, H), with the client's ``preset`` and a synthetic camera loop of
    ``synthetic_frames`` rendered into ``cache_dir``), or the ones already there when
    ``folder/key.txt`` says they were made from the same scene, arguments and commit.
    A process that fails or runs past ``timeout_s`` (default 900 s + 1 s per frame) raises
    :class:`ReliefError` naming the pair and its log."""
    scene = load_scene(scene_path)
    args = record_args(frames=frames, depth=depth, size=size, preset=preset,
                       synthetic_frames=synthetic_frames)
    key = " ".join([scene.scene_id, f"fps={scene.frames.fps:g}", *args, git_commit()])
    stamp = folder / "key.txt"
    paths = [folder / f"{face}.relrec" for face in faces]
    if stamp.exists() and stamp.read_text() == key and all(p.exists() for p in paths):
        return paths
    folder.mkdir(parents=True, exist_ok=True)
    stamp.unlink(missing_ok=True)
    logs = folder / "logs"
    logs.mkdir(exist_ok=True)
    cache = ["--cache-dir", str(cache_dir)] if cache_dir is not None else []
    timeout = timeout_s if timeout_s is not None else 900.0 + frames
    for face, path in tqdm(list(zip(faces, paths, strict=True)), desc=f"record ({depth})",
                           unit="pair", disable=not progress):
        path.unlink(missing_ok=True)
        run_relief(["record", "--scene", str(scene_path), "--pair", face, "--out", str(path),
                    *args, *cache], logs / f"{face}.log", timeout_s=timeout,
                   what=f"relief record for pair '{face}'")
    stamp.write_text(key)
    return paths
