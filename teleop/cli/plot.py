"""``palpate plot RECORDING [-o DIR]``: PNG figures of a recording (docs/recording.md, "Plots").

The figures are drawn by :func:`teleop.record.plots.plot_recording`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from teleop.record.plots import plot_recording


def add_plot_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", metavar="RECORDING", help="MCAP file written by 'palpate record'")
    p.add_argument("-o", "--output", metavar="DIR", help="output folder (default: <recording>_plots next to the file)")


def run_plot(args: argparse.Namespace) -> int:
    rec = Path(args.recording)
    out = Path(args.output) if args.output else rec.with_name(rec.stem + "_plots")
    written = plot_recording(rec, out)
    print(f"{len(written)} figures in {out}/:")
    for w in written:
        print(f"  {w.name}")
    return 0
