"""``kite-bag info BAG`` and ``kite-bag recover BAG``.

``info``: what metadata.yaml says (format, storage, start, duration, messages) and per
topic the type, count, rate, RIHS01 type hash and offered QoS. ``recover``: rebuild a
killed recording (a .mcap without its end and no metadata.yaml), or a bag whose
metadata.yaml or .mcap is unreadable, into a valid bag with every message of its complete
chunks (:func:`kite_control.bags.recover.recover`); an intact bag (readable metadata.yaml,
complete and readable .mcap) is left alone. Both print JSON with ``--json``; a missing
path or a directory that is not a bag gives one line on stderr and status 2; a recovery
that cannot be written (a full disk) one line and status 1, the bag left as it was.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from kite_control.bags.info import BagError, BagInfo, bag_info
from kite_control.cli import OneLineParser

PROG = 'kite-bag'


def _qos_text(profiles: list[dict[str, Any]]) -> str:
    if not profiles:
        return '-'
    texts = []
    for q in profiles:
        depth = q.get('depth')
        history = q.get('history', '?')
        keep = f"{history} {depth}" if depth else str(history)
        texts.append(f"{q.get('reliability', '?')}/{q.get('durability', '?')}/{keep}")
    return '; '.join(dict.fromkeys(texts))


def format_info(info: BagInfo) -> str:
    start = datetime.fromtimestamp(info.start_ns * 1e-9, tz=timezone.utc)
    lines = [
        f"bag:       {info.path}",
        f"format:    rosbag2 version {info.version}, storage {info.storage_identifier}, "
        f"written by {info.ros_distro or '?'}",
        f"files:     {', '.join(info.files)} ({info.size_bytes / 1e6:.3f} MB)",
        f"start:     {info.start_ns * 1e-9:.9f} s ({start:%Y-%m-%d %H:%M:%S} UTC)",
        f"duration:  {info.duration_s:.9f} s",
        f"messages:  {info.message_count}",
        f"topics:    {len(info.topics)}",
    ]
    rows = [['topic', 'type', 'count', 'rate [Hz]', 'offered QoS', 'type hash']]
    for t in info.topics:
        rate = f'{t.rate_hz:.4g}' if t.rate_hz is not None else '-'
        rows.append([t.name, t.type, str(t.count), rate, _qos_text(t.offered_qos),
                     t.type_hash or '-'])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        lines.append('  ' + '  '.join(c.rjust(w) if i in (2, 3) else c.ljust(w)
                                      for i, (c, w) in enumerate(zip(r, widths))).rstrip())
    return '\n'.join(lines)


def cmd_info(args) -> int:
    info = bag_info(args.bag)
    print(json.dumps(info.to_dict(), indent=2) if args.json else format_info(info))
    return 0


def cmd_recover(args) -> int:
    from kite_control.bags.recover import recover
    from kite_control.bags.writer import RecoveryError, RecoveryWriteError
    bag = Path(args.bag)
    if not bag.exists():
        raise BagError(f"{str(bag)!r} does not exist")
    if bag.is_dir() and not any(bag.glob('*.mcap')) and any((bag / 'bag').glob('*.mcap')):
        bag = bag / 'bag'  # a kite-run output folder
    if not bag.is_dir() or not any(bag.glob('*.mcap')):
        raise BagError(f"{str(bag)!r} is not a bag directory (no .mcap file in it)")
    try:
        report = recover(bag, keep_original=not args.discard_original)
    except RecoveryWriteError as err:
        print(f'{PROG} recover: {err}', file=sys.stderr, flush=True)
        return 1
    except RecoveryError as err:
        raise BagError(str(err)) from err
    result = {'bag': str(report.bag_dir), 'intact': report.intact,
              'damage': report.damage or None, 'counts': report.counts,
              'messages': report.messages, 'truncated_bytes': report.truncated_bytes,
              'original': str(report.original) if report.original else None,
              'original_metadata': (str(report.original_metadata)
                                    if report.original_metadata else None)}
    if args.json:
        print(json.dumps(result, indent=2))
    elif report.intact:
        print(f'{bag}: intact (readable metadata.yaml and a complete, readable .mcap), '
              'nothing to do')
    else:
        counts = ', '.join(f'{t} {n}' for t, n in report.counts.items()) or 'no topics'
        kept = [str(p) for p in (report.original, report.original_metadata) if p]
        kept_text = (f'; the damaged files are kept as {", ".join(kept)}' if kept
                     else '; the damaged file was removed')
        dropped = (f', dropped {report.truncated_bytes} bytes of torn tail'
                   if report.truncated_bytes else '')
        print(f'{bag}: damaged ({report.damage}): recovered {report.messages} messages '
              f'({counts}){dropped}{kept_text}')
    return 0


def parser() -> OneLineParser:
    ap = OneLineParser(prog=PROG, description='Inspect or recover a rosbag2 recording.')
    sub = ap.add_subparsers(dest='command', required=True, metavar='{info,recover}',
                            parser_class=OneLineParser)
    info = sub.add_parser('info', help='counts, duration, types, rates and QoS of a bag',
                          description='Print what a bag holds: format, start, duration, '
                                      'message counts, and per topic type, count, rate, '
                                      'offered QoS and type hash.')
    info.add_argument('bag', metavar='BAG',
                      help='rosbag2 directory, kite-run output folder or .mcap file of a bag')
    info.add_argument('--json', action='store_true', help='print JSON')
    info.set_defaults(func=cmd_info)
    rec = sub.add_parser('recover', help='rebuild a killed recording into a valid bag',
                         description='Rebuild a killed recording (no footer, no metadata.yaml) '
                                     'into a valid bag with every message of its complete '
                                     'chunks. An intact bag is left alone.')
    rec.add_argument('bag', metavar='BAG',
                     help='the bag directory (with one .mcap file) or a kite-run output folder')
    rec.add_argument('--discard-original', action='store_true',
                     help='remove the damaged file instead of keeping it as .truncated')
    rec.add_argument('--json', action='store_true', help='print JSON')
    rec.set_defaults(func=cmd_recover)
    return ap


def main(argv: Sequence[str] | None = None) -> None:
    args = parser().parse_args(argv)
    try:
        code = args.func(args)
    except BagError as err:
        print(f'{PROG} {args.command}: {err}', file=sys.stderr, flush=True)
        code = 2
    sys.exit(code)


if __name__ == '__main__':
    main()
