"""`relsvc analyze LOG [LOG ...] [--json] [--plots DIR]`: the command line of relsvc.analysis
(the metrics) and relsvc.plots (the paper's figures and Table 1), which know nothing of it."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from types import SimpleNamespace

from relsvc.analysis import analyze, format_report, load, mission_metrics
from relsvc.logs import LogError
from relsvc.plots import PlotsUnavailable, log_labels, plot_logs, table1_text


def main(argv=None, prog: str = "analyze") -> int:
    """`analyze LOG [LOG ...] [--json] [--plots DIR]`: the metrics of each log; exit status 2
    if a log could not be read or measured (the others are still reported)."""
    ap = argparse.ArgumentParser(prog=prog, description="Mission metrics (the paper's Table 1 and the "
                                 "operator's figures) from relsvc MCAP logs.")
    ap.add_argument("logs", nargs="+", metavar="LOG")
    ap.add_argument("--json", action="store_true", help="one JSON object per log, one per line")
    ap.add_argument("--plots", metavar="DIR", help="write the paper's Figures 4-9 (and Table 1 for two "
                    "or more logs) as PNG files into DIR")
    a = ap.parse_args(argv)
    status = 0
    datas, metrics = [], []
    for path in a.logs:
        d = None
        try:
            if a.plots:         # the figures need every tick: the whole log in memory
                d = load(path)
                m = mission_metrics(d.ticks, d.truth, d.events, d.recorder, d.sim_stalls)
                m["log"], m["controller"], m["complete"] = str(d.path), d.controller, d.complete
                if d.complete is False:
                    m["read_error"] = d.error
            else:
                m = analyze(path)
        except LogError as e:
            print(f"{prog}: {e}", file=sys.stderr)
            status = 2
            continue
        except ValueError as e:
            # still tell the operator what the daemon was doing: states and its last events
            print(f"{prog}: {path}: {e}{getattr(e, 'context', '')}", file=sys.stderr)
            status = 2
            continue
        except Exception as e:      # damaged content a reader let through: say so, no traceback
            print(f"{prog}: {path}: cannot analyse this log ({type(e).__name__}: {e})", file=sys.stderr)
            status = 2
            continue
        if m["complete"] is False:
            print(f"{prog}: {path}: partial read, analysed up to the last complete chunk "
                  f"({m['loop']['ticks']} ticks; {m['read_error']})", file=sys.stderr)
        # the plots' data, or what Table 1's labels need of it
        datas.append(d if d is not None else SimpleNamespace(controller=m["controller"], label=Path(path).stem,
                                                             path=Path(path)))
        metrics.append(m)
        print(json.dumps(m) if a.json else format_report(m), flush=True)
    if len(metrics) >= 2 and not a.json:
        print("\n" + table1_text(metrics, log_labels(datas)))
    if a.plots and datas:
        try:
            files = plot_logs(datas, metrics, a.plots)
        except PlotsUnavailable as e:
            print(f"{prog}: {e}", file=sys.stderr)
            return 2
        print(f"{prog}: wrote {', '.join(str(f) for f in files)}", file=sys.stderr)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
