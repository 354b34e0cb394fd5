"""The house in rooms: the import graph has no circles and nothing imports back up, the
ROS-free core imports without rclpy, and no room outgrows its walls."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ('kite_plant', 'kite_control')

#: Floors, lowest first: a module may import its own room and lower floors only (and
#: two rooms on one floor do not import each other).
FLOORS: dict[str, int] = {
    'kite_control': 1,                  # the package's (empty) face
    'kite_control.cli': 1,              # command-line helpers of the nodes and tools
    'kite_plant': 0,                    # model, parameters, wind, simulator, session, ...
    'kite_plant.ros': 1,                # the plant node and the ROS adapters
    'kite_control.ocp': 2,              # scenario tree, transcription
    'kite_control.estimation': 2,       # the EKF of state, E0, c_tilde and wind
    'kite_control.bags': 2,             # writer, reader, info, recovery, gaps, replay
    'kite_control.safety': 2,           # the height-safety monitor
    'kite_control.solvers': 3,          # IPOPT NMPC, periodic OCP, the fast path
    'kite_control.analysis': 3,         # figures, plots, orbits
    'kite_control.design': 4,           # YAML -> settings -> a controller
    'kite_control.nodes': 5,            # rclpy nodes (thin adapters)
    'kite_control.tools': 6,            # kite-run and the command lines
    'kite_control.experiments': 7,      # study, bench, chaos, the do-mpc peer
}
#: Rooms that may import rclpy (everything else imports without it), and the runner whose
#: fault injector is an rclpy node of its own.
ROS_ROOMS = ('kite_plant.ros', 'kite_control.nodes')
ROS_MODULES = ('kite_control.experiments.chaos',)


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob('*.py')):
            rel = path.relative_to(ROOT).with_suffix('')
            name = '.'.join(rel.parts)
            out[name[:-len('.__init__')] if name.endswith('.__init__') else name] = path
    return out


def _runtime_nodes(tree: ast.AST):
    """Every node except those under ``if TYPE_CHECKING:`` (imports for annotations only)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and getattr(child.test, 'id', '') == 'TYPE_CHECKING':
                todo.extend(child.orelse)
                continue
            todo.append(child)


def imports_of(path: Path, known: set[str]) -> set[str]:
    """The project modules a file imports (anywhere in it: lazy imports count; imports
    for annotations only, under ``if TYPE_CHECKING:``, do not)."""
    found = set()
    for node in _runtime_nodes(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f'{node.module}.{a.name}' for a in node.names]
        for name in names:
            while name and name not in known:
                name = name.rpartition('.')[0]
            if name:
                found.add(name)
    return found


def room(module: str) -> str:
    """The room (floor key) a module belongs to: its longest prefix in FLOORS."""
    parts = module.split('.')
    for n in range(len(parts), 0, -1):
        if '.'.join(parts[:n]) in FLOORS:
            return '.'.join(parts[:n])
    raise AssertionError(f'{module} is in no room of FLOORS')


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {m: imports_of(p, set(mods)) - {m} for m, p in mods.items()}


def circles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))
    sys.setrecursionlimit(10000)
    for v in g:
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_circles():
    g = graph()
    assert len(g) > 40
    assert circles(g) == []


def test_nothing_imports_back_up_or_sideways():
    wrong = []
    for module, targets in graph().items():
        here = room(module)
        for target in targets:
            there = room(target)
            if there != here and (FLOORS[there] >= FLOORS[here]
                                  and not here.startswith(there + '.')):
                wrong.append(f'{module} -> {target}')
    assert wrong == []


def test_the_core_imports_without_rclpy():
    core = [m for m in modules() if not room(m).startswith(ROS_ROOMS)
            and m not in ROS_MODULES + ('kite_control.experiments.dompc_peer',)]
    code = ("import sys, importlib\n"
            "for name in ('rclpy', 'rcl_interfaces', 'sensor_msgs', 'diagnostic_msgs',\n"
            "             'geometry_msgs', 'rosgraph_msgs', 'builtin_interfaces'):\n"
            "    sys.modules[name] = None\n"
            f"for m in {core!r}:\n"
            "    importlib.import_module(m)\n"
            "print(len(" + repr(core) + "))\n")
    proc = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert int(proc.stdout.split()[-1]) == len(core) > 30


def test_no_room_outgrows_its_walls():
    sizes = {m: len(p.read_text().splitlines()) for m, p in modules().items()}
    assert {m: n for m, n in sizes.items() if n > 500} == {}
    top = list((ROOT / 'kite_control').glob('*.py'))
    assert len(top) <= 6
    assert (ROOT / 'README.md').stat().st_size < 20_000


@pytest.mark.parametrize('room_name', sorted(FLOORS))
def test_every_room_exists_and_holds_modules(room_name):
    assert any(room(m) == room_name for m in modules())
