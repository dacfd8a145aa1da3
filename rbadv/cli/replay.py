"""``rbadv replay FILE``: read a .rrd or .mcap log back, print a summary, plot, re-log."""
from __future__ import annotations

import argparse
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="a .rrd recording or .mcap file written by rbadv")
    p.add_argument("--png", metavar="OUT", help="write trajectory plots (com x/y/z, diagnostics) to this PNG")
    p.add_argument("--rerun", metavar="OUT.rrd", help="re-log the file's trajectories into a rerun recording")


def run(args) -> int:
    from rbadv.recording.replay import plot_log, read_log, relog_rrd, summarize

    try:
        lc = read_log(args.file)
    except (ValueError, RuntimeError, OSError) as e:  # a missing, wrong or damaged log file
        print(f"rbadv: {args.file}: {' '.join(str(e).split())}" if args.file not in str(e) else
              f"rbadv: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print(summarize(lc))
    if args.png:
        print(f"plots: {plot_log(lc, args.png)}")
    if args.rerun:
        print(f"rerun recording: {relog_rrd(lc, args.rerun)}")
    return 0
