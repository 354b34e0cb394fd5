"""The recording format other tools read (rosbag2 Jazzy layout, type hashes, message
definitions), and ``kite-bag info`` / ``kite-bag recover``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from rosbags.typesys import Stores, get_typestore

from kite_control.bags.writer import BagWriter
from kite_control.tools.bag_cli import main
from kite_plant import topics as T
from test_recording import run_messages, to_cdr, write_run

JAZZY = get_typestore(Stores.ROS2_JAZZY)


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(list(argv))
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


def test_metadata_and_channels_follow_rosbag2_jazzy(tmp_path):
    bag = tmp_path / 'run'
    counts = write_run(bag, 10)  # log times 0 .. 2.7 s
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert (info['version'], info['storage_identifier']) == (9, 'mcap')
    assert info['duration'] == {'nanoseconds': 2_700_000_000}
    assert info['starting_time'] == {'nanoseconds_since_epoch': 0}
    assert info['message_count'] == 70 and info['relative_file_paths'] == ['run.mcap']
    assert info['files'][0]['path'] == 'run.mcap' and info['files'][0]['message_count'] == 70
    for entry in info['topics_with_message_count']:
        tm = entry['topic_metadata']
        assert entry['message_count'] == counts[tm['name']] == 10
        assert tm['serialization_format'] == 'cdr'
        assert tm['type_description_hash'] == JAZZY.hash_rihs01(tm['type'])
        (qos,) = tm['offered_qos_profiles']  # version 9: a list of profiles, not a string
        assert set(qos) >= {'history', 'depth', 'reliability', 'durability', 'deadline',
                            'lifespan', 'liveliness', 'liveliness_lease_duration'}
    with open(bag / 'run.mcap', 'rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(summary.channels) == 7
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == 'cdr' and schema.encoding == 'ros2msg'
        # as rosbag2 Jazzy's MCAP storage writes it
        assert channel.metadata['topic_type_hash'] == JAZZY.hash_rihs01(schema.name)
        assert yaml.safe_load(channel.metadata['offered_qos_profiles'])[0]['depth'] == 1000
        assert schema.name == T.TOPIC_TYPES[channel.topic]
        assert b'MSG: std_msgs/Header' in schema.data  # dependencies are included
    assert 'serialized_metadata' in metadata['rosbag2']


FOREIGN_READER = textwrap.dedent('''
    import importlib.abc, json, sys
    from pathlib import Path

    class Refuse(importlib.abc.MetaPathFinder):
        """Nothing of this package, of rclpy or of the ROS message packages: the bag's own
        message definitions must be enough (also holds with an editable install)."""
        BLOCKED = ('kite_plant', 'kite_control', 'rclpy', 'sensor_msgs', 'geometry_msgs',
                   'diagnostic_msgs', 'std_msgs', 'builtin_interfaces', 'rosgraph_msgs')

        def find_spec(self, name, path=None, target=None):
            if name.split('.')[0] in self.BLOCKED:
                raise ModuleNotFoundError(f'{name} is blocked here')
            return None

    sys.meta_path.insert(0, Refuse())
    try:
        import kite_control  # noqa: F401
        sys.exit('kite_control is importable')
    except ImportError:
        pass

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    bag = Path(sys.argv[1])
    out = {'rosbags': {}, 'mcap': {}}
    with AnyReader([bag]) as reader:
        for c, t, raw in reader.messages():
            msg = reader.deserialize(raw, c.msgtype)
            out['rosbags'].setdefault(c.topic, []).append(msg.header.stamp.nanosec)
    with open(next(bag.glob('*.mcap')), 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            out['mcap'].setdefault(channel.topic, []).append(decoded.header.stamp.nanosec)
    loaded = [m for m in sys.modules if m.split('.')[0] in Refuse.BLOCKED]
    out['loaded'] = loaded
    print(json.dumps(out))
''')


def test_a_recording_decodes_whole_with_rosbags_and_mcap_without_this_package(tmp_path):
    bag = tmp_path / 'run'
    write_run(bag, 12)
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}
    with tempfile.TemporaryDirectory() as cwd:  # not the repository: no package on the path
        proc = subprocess.run([sys.executable, '-c', FOREIGN_READER, str(bag)], cwd=cwd,
                              env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    expected = [int(round(k * 0.3e9)) % 1_000_000_000 for k in range(12)]
    for reader in ('rosbags', 'mcap'):
        assert set(out[reader]) == set(T.RECORDED_TOPICS)
        assert all(stamps == expected for stamps in out[reader].values()), reader
    assert out['loaded'] == []


def test_info_prints_counts_duration_rates_and_json(tmp_path, capsys):
    bag = tmp_path / 'run'
    write_run(bag, 11)  # 0 .. 3.0 s, Ts 0.3 s
    code, out, _ = run_cli(capsys, 'info', str(bag), '--json')
    assert code == 0
    info = json.loads(out)
    assert (info['version'], info['storage_identifier'], info['message_count']) == (9, 'mcap', 77)
    assert info['duration_ns'] == 3_000_000_000 and info['duration_s'] == pytest.approx(3.0)
    assert info['size_bytes'] == (bag / 'run.mcap').stat().st_size
    topics = {t['name']: t for t in info['topics']}
    assert set(topics) == set(T.RECORDED_TOPICS)
    for t in topics.values():
        assert t['count'] == 11 and t['rate_hz'] == pytest.approx(10 / 3.0)
        assert (t['first_ns'], t['last_ns']) == (0, 3_000_000_000)
        assert t['type_hash'] == JAZZY.hash_rihs01(t['type'])
        assert t['offered_qos'][0]['reliability'] == 'reliable'
    code, text, _ = run_cli(capsys, 'info', str(bag))
    assert code == 0
    assert 'duration:  3.000000000 s' in text and 'messages:  77' in text
    state_line = next(line for line in text.splitlines()
                      if line.strip().startswith('/kite/state '))
    assert state_line.split()[1:4] == ['sensor_msgs/msg/JointState', '11', '3.333']
    assert 'reliable/volatile/keep_last 1000' in state_line


def test_recover_rebuilds_a_killed_recording_and_leaves_an_intact_one(tmp_path, capsys):
    write_run(tmp_path / 'run', steps=20)  # 5 chunks of 4 steps
    with open(tmp_path / 'run' / 'run.mcap', 'rb') as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    torn = tmp_path / 'torn'
    torn.mkdir()
    data = (tmp_path / 'run' / 'run.mcap').read_bytes()
    (torn / 'torn.mcap').write_bytes(data[:chunks[2].chunk_start_offset + 10])
    code, _, err = run_cli(capsys, 'info', str(torn))
    assert code == 2 and "kite-bag recover" in err and len(err.strip().splitlines()) == 1
    code, out, _ = run_cli(capsys, 'recover', str(torn), '--json')
    assert code == 0
    report = json.loads(out)
    assert not report['intact'] and report['messages'] == 8 * 7  # chunks 0 and 1
    assert report['counts'] == dict.fromkeys(T.RECORDED_TOPICS, 8)
    assert report['truncated_bytes'] == 10 and report['original'].endswith('torn.mcap.truncated')
    code, out, _ = run_cli(capsys, 'info', str(torn), '--json')
    assert code == 0 and json.loads(out)['message_count'] == 56
    code, text, err = run_cli(capsys, 'recover', str(torn))
    assert code == 0 and 'intact' in text and 'Traceback' not in err
    # human-readable report of a recovery, discarding the damaged file
    torn2 = tmp_path / 'torn2'
    torn2.mkdir()
    (torn2 / 'torn2.mcap').write_bytes(data[:chunks[1].chunk_start_offset + 10])
    code, text, _ = run_cli(capsys, 'recover', str(torn2), '--discard-original')
    assert code == 0 and 'recovered 28 messages' in text and 'removed' in text
    assert sorted(p.name for p in torn2.iterdir()) == ['metadata.yaml', 'torn2.mcap']


def test_kite_bag_gives_one_line_errors_for_a_missing_path_or_not_a_bag(tmp_path, capsys):
    (tmp_path / 'plain').mkdir()
    (tmp_path / 'plain' / 'notes.txt').write_text('x')
    (tmp_path / 'garbage').mkdir()
    (tmp_path / 'garbage' / 'garbage.mcap').write_bytes(b'not an mcap file at all')
    cases = [(('info', str(tmp_path / 'missing')), 'does not exist'),
             (('recover', str(tmp_path / 'missing')), 'does not exist'),
             (('info', str(tmp_path / 'plain')), 'is not a rosbag2 directory'),
             (('recover', str(tmp_path / 'plain')), 'is not a bag directory (no .mcap file'),
             (('recover', str(tmp_path / 'garbage')), 'is not an MCAP file'),
             (('info', str(tmp_path / 'plain' / 'notes.txt')), 'is not a rosbag2 directory'),
             (('frobnicate',), "invalid choice: 'frobnicate'"),
             ((), 'the following arguments are required')]
    for argv, message in cases:
        code, out, err = run_cli(capsys, *argv)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith('kite-bag'), (argv, err)
        assert message in lines[0], (argv, err)
    for argv in (['--help'], ['info', '--help'], ['recover', '--help']):
        code, out, _ = run_cli(capsys, *argv)
        assert code == 0 and 'usage: kite-bag' in out


def test_a_writer_bag_with_an_extra_topic_type_keeps_its_hash(tmp_path):
    with BagWriter(tmp_path / 'x', {T.STATE: T.TOPIC_TYPES[T.STATE],
                                    '/count': 'std_msgs/msg/Int32'}) as writer:
        writer.write(T.STATE, 5, to_cdr(run_messages(0)[T.STATE]))
    with open(tmp_path / 'x' / 'x.mcap', 'rb') as f:
        channels = {c.topic: c.metadata for c in make_reader(f).get_summary().channels.values()}
    assert channels['/count']['topic_type_hash'] == JAZZY.hash_rihs01('std_msgs/msg/Int32')
    assert Path(tmp_path / 'x' / 'metadata.yaml').read_text().count('RIHS01_') == 2
