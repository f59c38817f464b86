#!/usr/bin/env python3
"""
Write the Foxglove layout of the monitor's outputs: ``config/foxglove/tosm_monitor.json``.

Built by ``tosm_monitor.ros.foxglove_view.layout`` with the Foxglove SDK's typed layout builders
(``foxglove-sdk``); ``test/test_foxglove.py`` checks that the file is what this script
writes and that every topic and field it names is in the scored bag of ``tosm_replay
--write-bag``.  Run ``python scripts/make_foxglove_layout.py`` after changing the layout; the
output is deterministic.  ``--node`` and ``--frame`` write a layout for another node name or
namespace (``/robot1/tosm_monitor``) and base frame.
"""

import argparse
import json
from pathlib import Path
import sys

from tosm_monitor.ros.foxglove_view import layout

TARGET = Path(__file__).resolve().parent.parent / 'config' / 'foxglove' / 'tosm_monitor.json'


def layout_text(node: str = '/tosm_monitor', frame: str = 'base_link') -> str:
    """Return the layout file's text (indented JSON)."""
    return json.dumps(json.loads(layout(node, frame).to_json()), indent=2,
                      ensure_ascii=False) + '\n'


def main() -> int:
    """Write the layout file."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--output', type=Path, default=TARGET)
    parser.add_argument('--node', default='/tosm_monitor')
    parser.add_argument('--frame', default='base_link')
    args = parser.parse_args()
    args.output.write_text(layout_text(args.node, args.frame))
    print(f'wrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
