"""``relief bench KIND``: dispatch to the bench of each part of the system (imported only
when asked for), each writing the bench JSON of common.bench."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from common.cliargs import summary
from common.errors import ReliefError

#: kind -> module with ``main(argv) -> int``
BENCHES: dict[str, str] = {
    "stereo": "capture_client.stereo.bench",
    "client": "capture_client.bench",
    "take": "capture_client.take_bench",
    "codec": "common.app.codec_bench",
    "render": "render_server.bench",
    "e2e": "common.app.e2e_bench",
    "transport": "common.app.transport_bench",
    "export": "common.export.bench",
    "calibration": "common.app.calibration_bench",
}


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief bench", description=summary(__doc__))
    parser.add_argument("kind", choices=sorted(BENCHES), help="which benchmark")
    argv = list(argv)
    # the kind is the first word; everything after it (``--help`` included) is that
    # bench's own, so `relief bench stereo --help` lists the stereo bench's options
    if argv and argv[0] in BENCHES:
        kind, rest = argv[0], argv[1:]
    else:
        kind, rest = parser.parse_args(argv[:1] or argv).kind, argv[1:]
    try:
        module = importlib.import_module(BENCHES[kind])
    except ModuleNotFoundError as exc:
        raise ReliefError(f"'relief bench {kind}' is not built yet") from exc
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
