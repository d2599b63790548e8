"""The env registry (compdiffuser.envs): every family found by its manifest name and answering the whole
protocol, no code outside the registry comparing env names, and no import cycle in the library."""

import ast
import re
from pathlib import Path

import pytest

from compdiffuser import envs
from compdiffuser.envs import Env, env_names, get_env

ROOT = Path(__file__).resolve().parent.parent
# A comparison of an env name, or a switch on one (``is_cube``, a graph's ``timed`` flag), outside the registry.
NAME_SWITCH = re.compile(
    r'(==|!=)\s*"(pointmaze|cube-single)"|"(pointmaze|cube-single)"\s*(==|!=)|in \("pointmaze"|\bis_cube\b|\.timed\b'
)


def test_families_are_found_by_the_names_manifests_record():
    assert set(env_names()) >= {"pointmaze", "cube-single"}
    assert all(get_env(name).name == name for name in env_names())
    with pytest.raises(ValueError, match=r"env: expected one of \[.*'pointmaze'.*\], got 'nowhere'"):
        get_env("nowhere")
    with pytest.raises(ValueError, match="registered twice"):
        envs.register(type("Impostor", (), {"name": "pointmaze"})())


def test_every_family_answers_the_whole_protocol():
    members = {name for name in dir(Env) if not name.startswith("_")} | set(Env.__annotations__)
    for name in env_names():
        missing = sorted(m for m in members if not hasattr(get_env(name), m))
        assert not missing, f"{name} lacks {missing}"


def test_no_code_outside_the_registry_compares_env_names():
    found = [
        f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
        for folder in ("compdiffuser", "server", "client", "bench")
        for path in sorted((ROOT / folder).rglob("*.py"))
        if "envs" not in path.relative_to(ROOT / folder).parts
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if NAME_SWITCH.search(line)
    ]
    assert not found, "ask compdiffuser.envs.get_env(...) instead:\n" + "\n".join(found)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """The library modules ``path`` imports, at module level or inside functions, outside ``if TYPE_CHECKING``."""
    tree = ast.parse(path.read_text())
    typing_only = {
        id(node)
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
        for statement in block.body
        for node in ast.walk(statement)
    }
    names = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom) and node.module:
            names |= {node.module} | {f"{node.module}.{alias.name}" for alias in node.names}
        elif isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
    return names & modules


def test_the_library_has_no_import_cycle():
    paths = {
        ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): path
        for path in (ROOT / "compdiffuser").rglob("*.py")
    }
    graph = {module: _imports(path, set(paths)) - {module} for module, path in paths.items()}

    def reaches(start: str, target: str) -> bool:
        seen, todo = set(), [start]
        while todo:
            module = todo.pop()
            if module == target:
                return True
            if module not in seen:
                seen.add(module)
                todo.extend(graph[module])
        return False

    cycles = sorted(f"{a} <-> {b}" for a in graph for b in graph[a] if a < b and reaches(b, a))
    assert not cycles, cycles
