"""Benchmark records and their shared command line (DESIGN.md "Bench JSON").

``records``: the JSON header (commit, machine, versions), timing discipline, tables;
``args``: the flags every bench shares. ``relief bench KIND`` dispatches from
``common.app.bench_cli``.
"""

from common.bench.args import bench_parser
from common.bench.records import (
    format_table,
    git_commit,
    machine_info,
    time_call,
    versions,
    write_report,
)

__all__ = ["bench_parser", "format_table", "git_commit", "machine_info", "time_call",
           "versions", "write_report"]
