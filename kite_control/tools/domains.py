"""The ROS domain of a closed-loop run (ROS-free apart from a lazy graph probe): a
ROS_DOMAIN_ID that no live node is on, held through a lock file so parallel runs on one
machine never share a DDS domain (or, under a namespace, share it only with loops of
other namespaces), and the PIDs of the nodes started on it, so the orphans of a killed
run are seen by the next one.
"""

from __future__ import annotations

import errno
import fcntl
import math
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import IO, Any

from kite_plant.params import SettingsError
from kite_plant.parent_watch import ORPHAN_GRACE_S

#: Environment variable: the file in which :class:`NodeProcess` records the PIDs it
#: starts on a domain (see :class:`DomainLock`).
DOMAIN_PIDS_ENV = 'KITE_DOMAIN_PIDS'
#: Highest ROS_DOMAIN_ID: Fast DDS' ports 7400 + 250 d (+ participant offsets) stay
#: below 65536 only up to 232.
DOMAIN_ID_MAX = 232
#: The executables whose processes count as "our nodes" in a PID record.
NODE_EXECUTABLES = ('plant_node', 'nmpc_node', 'recorder_node', 'monitor_node',
                    'replay_node', 'lifecycle_manager', 'estimator_node')


#: [s] the graph probe waits for the names of the nodes on a domain whose DDS ports
#: are held (discovery of a node took 0.05 to 1.9 s here).
GRAPH_WAIT_S = 3.0
#: [s] the graph probe waits on a domain whose DDS ports are all free: 0 skips it (no
#: participant, so no node can be on it); ``KITE_GRAPH_PROBE_S`` overrides.
GRAPH_PROBE_FREE_S = 0.0
#: [s] an explicitly requested domain waits for the nodes of a killed earlier run to
#: end themselves (their :class:`ParentWatch` ends them within ORPHAN_GRACE_S).
ORPHAN_WAIT_S = ORPHAN_GRACE_S + 2.0


def domain_ports(domain: int) -> range:
    """The UDP ports of a DDS domain in Fast DDS' default port mapping: multicast
    discovery 7400 + 250 d, unicast 7410 + 250 d + 2 participant (+1 for user data)."""
    return range(7400 + 250 * domain, 7650 + 250 * domain)


def check_domain_id(value: Any) -> int:
    """``value`` as a ROS_DOMAIN_ID, or SettingsError: an integer in 0..232 (rclpy maps
    -1 silently to 0; Fast DDS' ports need d <= 232) whose discovery ports 7400 + 250 d
    and 7410 + 250 d no program other than a DDS participant holds."""
    allowed = f'an integer in 0..{DOMAIN_ID_MAX} (Fast DDS ports 7400 + 250 d)'
    if isinstance(value, bool) or not isinstance(value, int):
        raise SettingsError('domain_id', value, allowed)
    if not 0 <= value <= DOMAIN_ID_MAX:
        raise SettingsError('domain_id', value, allowed)
    held = port_collisions(int(value))
    if held:
        raise SettingsError('domain_id', value, f'{allowed} whose DDS discovery ports no '
                                                f'other program holds ({"; ".join(held)})')
    return int(value)


def port_collisions(domain: int) -> list[str]:
    """The discovery ports of ``domain`` bound by something other than a DDS
    participant: a UDP bind on 127.0.0.1 with SO_REUSEADDR fails with EADDRINUSE."""
    held = []
    for port in (7400 + 250 * domain, 7410 + 250 * domain):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(('127.0.0.1', port))
        except OSError as err:
            if err.errno != errno.EADDRINUSE:
                raise
            owners = _socket_owners(_udp_sockets().get(port, set()))
            if not any(_is_dds(pid) for pid in owners.values()):
                who = ', '.join(_describe(pid) for pid in sorted(set(owners.values())))
                held.append(f'UDP port {port} is held by {who or "another user"}')
        finally:
            sock.close()
    return held


def _udp_sockets() -> dict[int, set[str]]:
    """Bound UDP ports of this network namespace -> socket inodes (/proc/net/udp*)."""
    ports: dict[int, set[str]] = {}
    for table in ('/proc/net/udp', '/proc/net/udp6'):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) > 9:
                ports.setdefault(int(cols[1].rsplit(':', 1)[1], 16), set()).add(cols[9])
    return ports


def _socket_owners(inodes: set[str]) -> dict[str, int]:
    """Socket inode -> PID of a process holding it (only this user's are readable)."""
    owners: dict[str, int] = {}
    if not inodes:
        return owners
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            for fd in (entry / 'fd').iterdir():
                link = os.readlink(fd)
                if link.startswith('socket:[') and link[8:-1] in inodes:
                    owners[link[8:-1]] = int(entry.name)
        except OSError:
            continue
    return owners


def _is_dds(pid: int) -> bool:
    """True when process ``pid`` has Fast DDS loaded (a DDS participant's process)."""
    try:
        maps = Path(f'/proc/{pid}/maps').read_bytes()
    except OSError:
        return False
    return b'libfastrtps' in maps or b'libfastdds' in maps


def _cmdline(pid: int) -> str:
    try:
        raw = Path(f'/proc/{pid}/cmdline').read_bytes()
    except OSError:
        return ''
    return ' '.join(raw.replace(b'\0', b' ').decode(errors='replace').split())


def _describe(pid: int) -> str:
    cmd = _cmdline(pid)
    return f'PID {pid} ({cmd[:80]})' if cmd else f'PID {pid}'


def _start_time(pid: int) -> str | None:
    """The start time of ``pid`` (/proc/<pid>/stat field 22): tells a reused PID apart."""
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return None
    return stat.rsplit(')', 1)[1].split()[19]


def is_node_process(pid: int) -> bool:
    """True when ``pid`` is alive and its command line is one of this package's nodes."""
    cmd = _cmdline(pid)
    return any(exe in cmd for exe in NODE_EXECUTABLES)


def record_pid(path: str | Path, pid: int) -> None:
    """Append ``pid`` (with its start time) to a domain's PID record."""
    with open(path, 'a', encoding='utf-8') as f:
        f.write(f'{pid} {_start_time(pid) or "-"}\n')


def recorded_alive(path: str | Path) -> list[int]:
    """The PIDs of a domain's record that are still the node processes recorded."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError:
        return []
    alive = []
    for line in lines:
        parts = line.split()
        if len(parts) == 2 and parts[0].isdigit():
            pid = int(parts[0])
            if parts[1] in ('-', _start_time(pid)) and is_node_process(pid):
                alive.append(pid)
    return alive


def domain_participants(domain: int) -> list[str]:
    """The processes with a DDS participant on ``domain``: this user's by PID and
    command, others' as "another user". Instant, unlike the graph, and a participant
    without nodes counts too. A participant holds the domain's multicast port or a
    unicast pair 7410 + 250 d + 2 i, + 1; a lone port of the range (above domain 101
    it overlaps the ephemeral ports, where any process may draw one) does not count."""
    sockets = {port: ino for port, ino in _udp_sockets().items() if port in domain_ports(domain)}
    owners = _socket_owners(set().union(*sockets.values()) if sockets else set())
    ports_of: dict[int | None, set[int]] = {}
    for port, inodes in sockets.items():
        for ino in inodes:
            ports_of.setdefault(owners.get(ino), set()).add(port)
    found = []
    for pid, ports in ports_of.items():
        if pid == os.getpid() or not _participant_ports(domain, ports):
            continue
        if pid is None:
            found.append(f'a process of another user (UDP ports {sorted(ports)})')
        elif _is_dds(pid):
            found.append(_describe(pid))
    return sorted(found)


def _participant_ports(domain: int, ports: set[int]) -> bool:
    """True when ``ports`` (of one process) are those of a participant on ``domain``."""
    base = 7400 + 250 * domain
    return base in ports or any(p in ports and p + 1 in ports
                                for p in range(base + 10, base + 250, 2))


def domain_nodes(domain: int, wait_s: float = GRAPH_WAIT_S, namespace: str = '') -> list[str]:
    """The ROS nodes on ``domain`` (under ``namespace`` only, when given) that a probe
    node sees within ``wait_s`` (it returns as soon as it sees one). rclpy is imported
    here, so this module stays importable without it; the probe uses its own Context, no
    signal handlers and no log file, and (like the runs) localhost discovery."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    me = f'kite_domain_probe_{os.getpid()}'
    saved = os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    ctx = Context()
    try:
        rclpy.init(args=[me, '--ros-args', '--disable-external-lib-logs'], context=ctx,
                   domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    finally:
        if saved is None:
            os.environ.pop('ROS_AUTOMATIC_DISCOVERY_RANGE')
        else:
            os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = saved
    node = None
    try:
        node = rclpy.create_node(me, context=ctx, enable_rosout=False,
                                 start_parameter_services=False)
        t_end = time.monotonic() + wait_s
        while True:
            names = sorted(f"{ns.rstrip('/')}/{n}"
                           for n, ns in node.get_node_names_and_namespaces() if n != me
                           and (not namespace or f'{ns}/'.startswith(f'/{namespace}/')))
            if names or time.monotonic() >= t_end:
                return names
            time.sleep(0.05)
    finally:
        if node is not None:
            node.destroy_node()
        ctx.try_shutdown()


def _graph_probe_free_s() -> float:
    try:
        value = float(os.environ.get('KITE_GRAPH_PROBE_S', GRAPH_PROBE_FREE_S))
    except ValueError:
        return GRAPH_PROBE_FREE_S
    return value if math.isfinite(value) and value > 0 else 0.0


def domain_in_use(domain: int, record: Path | None = None, wait_s: float = 0.0,
                  namespace: str = '') -> str:
    """What is alive on ``domain``, '' when nothing: node processes recorded by an
    earlier holder (waited for up to ``wait_s``: orphans of a killed run end
    themselves), then DDS participants (ports) and the nodes of the ROS graph. With a
    ``namespace``, only what is alive under it counts (other loops share the domain)."""
    t_end = time.monotonic() + wait_s
    left = recorded_alive(record) if record else []
    while left and time.monotonic() < t_end:
        time.sleep(0.1)
        left = recorded_alive(record)
    if left:
        return ('node processes of an earlier run are still running: '
                + ', '.join(_describe(pid) for pid in left))
    participants = domain_participants(domain)
    probe_s = GRAPH_WAIT_S if participants else _graph_probe_free_s()
    nodes = domain_nodes(domain, probe_s, namespace) if probe_s > 0 else []
    if namespace:
        return f"live ROS nodes {', '.join(nodes)} under /{namespace}" if nodes else ''
    if not (participants or nodes):
        return ''
    return (f"live ROS nodes {', '.join(nodes) if nodes else '(none named yet)'} in "
            f"{', '.join(participants) if participants else 'a DDS participant'}")


class DomainLock:
    """Holds a ROS_DOMAIN_ID for this process through a lock file, so parallel runs on
    one machine never share a DDS domain, and never takes a domain with live nodes on
    it (the orphans of a killed run, a stray node): automatic choice (1..100) skips
    such a domain; an explicit ``preferred`` one is refused with a SettingsError naming
    what is alive. The PIDs a holder starts on the domain are recorded beside the lock
    (``DOMAIN_PIDS_ENV`` in :meth:`environment` makes :class:`NodeProcess` record them),
    so the next holder sees a previous holder's survivors at once.

    A loop under a ``namespace`` on an explicit domain holds the pair (domain,
    namespace) instead: loops of other namespaces may share the domain (their topics
    do not meet), and only nodes under its own namespace make the pair busy."""

    def __init__(self, preferred: int | None = None, namespace: str = '') -> None:
        self.domain: int | None = None
        self.namespace = namespace if preferred is not None else ''
        self._file: IO | None = None
        self.folder = Path(tempfile.gettempdir()) / 'kite_towing_domains'
        self.folder.mkdir(exist_ok=True)
        #: Domains passed over in automatic choice -> what was alive on them.
        self.skipped: dict[int, str] = {}
        if preferred is not None:
            self._acquire_explicit(check_domain_id(preferred))
        else:
            self._acquire_automatic()

    def _key(self, domain: int) -> str:
        return f"{domain}@{self.namespace.replace('/', '.')}" if self.namespace else str(domain)

    def record_path(self, domain: int | None = None) -> Path:
        """The file of the PIDs started on ``domain`` (default: the held one)."""
        return self.folder / f'{self._key(self.domain if domain is None else domain)}.pids'

    def _try_lock(self, domain: int) -> IO | None:
        f = open(self.folder / f'{self._key(domain)}.lock', 'a+', encoding='utf-8')
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            return None
        return f

    def _take(self, domain: int, f: IO) -> None:
        f.seek(0)
        f.truncate()
        f.write(f'{os.getpid()}\n')
        f.flush()
        self.domain, self._file = domain, f
        self.record_path().write_text('')

    def _acquire_explicit(self, domain: int) -> None:
        f = self._try_lock(domain)
        under = f' under /{self.namespace}' if self.namespace else ''
        if f is None:
            lock = self.folder / f'{self._key(domain)}.lock'
            raise SettingsError('domain_id', domain, f'a ROS domain no other kite run holds'
                                                     f'{under} (its lock {lock} is held)')
        busy = domain_in_use(domain, self.record_path(domain), ORPHAN_WAIT_S, self.namespace)
        if busy:
            f.close()
            raise SettingsError('domain_id', domain, f'a ROS domain without live nodes{under} '
                                                     f'(on domain {domain}: {busy})')
        self._take(domain, f)

    def _acquire_automatic(self) -> None:
        for d in [1 + (os.getpid() + i) % 100 for i in range(100)]:
            f = self._try_lock(d)
            if f is None:
                continue
            busy = domain_in_use(d, self.record_path(d))
            if busy:
                f.close()
                self.skipped[d] = busy
                continue
            self._take(d, f)
            return
        raise RuntimeError('no free ROS domain id in 1..100 (held by other runs or with '
                           f'live nodes: {len(self.skipped)} of them with live nodes)')

    def environment(self) -> dict[str, str]:
        """What the environment of the nodes started on the domain needs."""
        return {DOMAIN_PIDS_ENV: str(self.record_path())} if self.domain is not None else {}

    def release(self) -> None:
        if self._file is not None:
            alive = recorded_alive(self.record_path())
            self.record_path().write_text(
                ''.join(f'{pid} {_start_time(pid) or "-"}\n' for pid in alive))
            self._file.close()
            self._file = None

    def __enter__(self) -> 'DomainLock':
        return self

    def __exit__(self, *exc) -> None:
        self.release()
