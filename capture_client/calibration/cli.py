"""``relief calibrate``: one pair from board images (``capture_client.calibrate``), or
``relief calibrate studio``: every pair of a studio from its own cameras, in one studio frame
(``capture_client.calibration.studio``). The dispatch lives here, above both, so the pair's
calibration module never imports the studio's, which builds on its types.
"""

from __future__ import annotations

from collections.abc import Sequence


def main(argv: Sequence[str]) -> int:
    argv = list(argv)
    if argv and argv[0] == "studio":
        from capture_client.calibration.studio import main as studio_main
        return studio_main(argv[1:])
    from capture_client.calibrate import main as pair_main
    return pair_main(argv)
