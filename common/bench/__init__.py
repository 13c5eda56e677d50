"""What every ``relief bench`` shares, written once: records, flags, takes, scores, timing, plots.

``records``: the JSON header (commit, machine, versions) and the table; ``args``: the flags
every bench spells alike; ``takes``: one recording per pair made by ``relief record`` as a
process, kept while the scene, arguments and commit are the same (read back with
``common.protocol.tracks``); ``quality``: PSNR and SSIM over the object; ``timing``: wall
clock and CPU time; ``plots``: matplotlib without a display. Nothing here imports either
side. Each bench stays beside what it measures, so the layering rule keeps it to its own
side's internals and makes it reach the other side through a contract (a recording, a CLI):
``capture_client.bench`` (client), ``capture_client.take_bench`` (take),
``capture_client.stereo.bench`` (stereo), ``render_server.bench`` (render),
``common.export.bench`` (export), and in ``common.app``, which alone may import both sides
and start the processes, the system benches (e2e, codec, transport, calibration). ``relief
bench KIND`` dispatches from ``common.app.bench_cli``.
"""

from common.bench.args import bench_parser
from common.bench.records import format_table, git_commit, machine_info, versions, write_report
from common.bench.timing import time_call

__all__ = ["bench_parser", "format_table", "git_commit", "machine_info", "time_call",
           "versions", "write_report"]
