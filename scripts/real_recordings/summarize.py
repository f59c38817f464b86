#!/usr/bin/env python3
"""
Print one line per replay written by run_replays.sh or run_sensitivity.sh.

    python summarize.py OUT/replay

Per run: duration, share of joint states with a margin, min φ (time from the start, axis),
φ percentiles from timeseries.csv, time in WARN and CRITICAL, then the summary's data problems,
warnings and the predicted margin's minimum.
"""

import csv
import json
from pathlib import Path
import sys

import numpy as np


def line(run: str, d: dict, phi: np.ndarray) -> str:
    """Return the one-line summary of one run."""
    js = d['messages_read'].get('/joint_states', 0)
    pct = np.percentile(phi, [0.1, 1, 50]) if len(phi) else [np.nan] * 3
    dur = d['duration']
    warn, crit = d['time_in_warn'], d['time_in_critical']
    return (f"{run:<28} {dur:6.1f}s margins {d['samples_evaluated']:>6}/{js} = "
            f"{100 * d['samples_evaluated'] / js:6.2f}%  min φ {d['min_margin']:+.3f} "
            f"(t+{d['min_margin_time'] - d['start']:.1f}s, axis {d['min_margin_axis']})  "
            f'φ p0.1/p1/p50 {pct[0]:+.3f}/{pct[1]:+.3f}/{pct[2]:+.3f}  '
            f'WARN {warn:.2f}s ({100 * warn / dur:.2f}%)  CRIT {crit:.2f}s '
            f"({100 * crit / dur:.2f}%)  episodes {len(d['episodes'])}  max {d['max_level']}")


def main() -> None:
    """Print the table."""
    root = Path(sys.argv[1] if len(sys.argv) > 1 else 'out/real_recordings/replay')
    for summary in sorted(root.glob('*/*/summary.json')):
        d = json.loads(summary.read_text())
        run = summary.parent.parent.name
        if d['status'] == 'error':
            print(f"{run}: ERROR {d['errors']}")
            continue
        series = summary.parent / 'timeseries.csv'
        phi = np.array([float(r['margin']) for r in csv.DictReader(series.open())]
                       if series.exists() else [])
        print(line(run, d, phi))
        keys = ('no_margin_samples', 'rejected', 'gaps', 'warnings', 'velocities_unused')
        extra = {k: d[k] for k in keys if d.get(k)}
        if d.get('prediction'):
            extra['prediction'] = {k: d['prediction'][k]
                                   for k in ('min_predicted_margin', 'min_time_to_critical')}
        for k, v in extra.items():
            print(f'      {k}: {json.dumps(v, ensure_ascii=False)[:400]}')


if __name__ == '__main__':
    main()
