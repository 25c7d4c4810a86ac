"""The rooms of the house and the directions their imports may take (docs/architecture.md).

=====================  ==========================================================
room                   may import (of the project)
=====================  ==========================================================
ecu_fdi.contract       ecu_fdi.contract (and the ``ecu_fdi`` package face)
ecu_fdi.core           ecu_fdi.contract, ecu_fdi.core
ecu_fdi.shell          ecu_fdi.contract, ecu_fdi.core, ecu_fdi.shell
plant_sim              ecu_fdi.contract, plant_sim (not the bench)
plant_sim.bench        everything: it joins the plant and the diagnoser
=====================  ==========================================================

So the diagnoser never imports the plant (it runs against real sensors), the plant knows
the bus contract only, and the contract knows nothing of either side.
"""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

ALLOWED = {
    "ecu_fdi.contract": ("ecu_fdi.contract",),
    "ecu_fdi.core": ("ecu_fdi.contract", "ecu_fdi.core"),
    "ecu_fdi.shell": ("ecu_fdi.contract", "ecu_fdi.core", "ecu_fdi.shell"),
    "plant_sim": ("ecu_fdi.contract", "plant_sim"),
    "plant_sim.bench": ("ecu_fdi", "plant_sim"),
}
#: ``ecu_fdi/__init__.py`` only re-exports the contract's errors and the version
FACE = "ecu_fdi"


def room_of(module: str) -> str | None:
    """The room a module belongs to: the longest prefix in ALLOWED (None for the package faces)."""
    best = None
    for room in ALLOWED:
        if (module == room or module.startswith(room + ".")) and (best is None or len(room) > len(best)):
            best = room
    return best


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, module: str) -> list[tuple[int, str]]:
    """Every module ``path`` imports (top level and inside functions), absolute, with its line."""
    out = []
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: resolve against the package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
            out += [(node.lineno, f"{name}.{a.name}") for a in node.names if room_of(f"{name}.{a.name}")]
    return out


def violations(root: Path) -> list[str]:
    """``file:line: room imports target`` for every import against the table above."""
    bad = []
    for pkg in ("ecu_fdi", "plant_sim"):
        for path in sorted((root / pkg).rglob("*.py")):
            module = module_name(path, root)
            room = room_of(module)
            if room is None:  # a package face (ecu_fdi/__init__.py)
                room = "ecu_fdi.contract" if module == FACE else module
            for line, target in imports_of(path, module):
                if target.split(".")[0] not in ("ecu_fdi", "plant_sim") or target == FACE:
                    continue
                if not any(target == ok or target.startswith(ok + ".") for ok in ALLOWED[room]):
                    bad.append(f"{path.relative_to(root)}:{line}: {room} imports {target}")
    return bad


def test_every_import_follows_the_allowed_directions():
    assert violations(ROOT) == []


def test_a_forbidden_import_is_caught(tmp_path):
    # a deliberate one in a copy of the layout: the plant reaching into the diagnoser's core
    for pkg in ("ecu_fdi/contract", "ecu_fdi/core", "plant_sim/bench"):
        (tmp_path / pkg).mkdir(parents=True)
    (tmp_path / "ecu_fdi" / "core" / "rx.py").write_text("from ecu_fdi.contract.frame import Frame\n")
    (tmp_path / "ecu_fdi" / "contract" / "frame.py").write_text("import numpy\n")
    (tmp_path / "plant_sim" / "sensors.py").write_text("import math\n\ndef f():\n    from ecu_fdi.core import rx\n")
    (tmp_path / "plant_sim" / "bench" / "hil.py").write_text("from ecu_fdi.core.rx import Receiver\n")
    (tmp_path / "ecu_fdi" / "contract" / "dbc.py").write_text("from ..core.rx import Receiver\n")
    assert violations(tmp_path) == [
        "ecu_fdi/contract/dbc.py:1: ecu_fdi.contract imports ecu_fdi.core.rx",
        "ecu_fdi/contract/dbc.py:1: ecu_fdi.contract imports ecu_fdi.core.rx.Receiver",
        "plant_sim/sensors.py:4: plant_sim imports ecu_fdi.core",
        "plant_sim/sensors.py:4: plant_sim imports ecu_fdi.core.rx",
    ]


def _loaded_by(modules: list[str], prefixes: tuple[str, ...]) -> list[str]:
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in modules)
        + f"print(sorted(k for k in sys.modules if k.startswith({prefixes!r})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return ast.literal_eval(out.strip())


def test_importing_every_diagnoser_module_loads_no_plant_code():
    modules = sorted(module_name(p, ROOT) for p in (ROOT / "ecu_fdi").rglob("*.py"))
    assert _loaded_by(modules, ("plant_sim",)) == []


def test_importing_the_plant_loads_only_the_contract_of_the_diagnoser():
    modules = sorted(
        module_name(p, ROOT) for p in (ROOT / "plant_sim").rglob("*.py") if "bench" not in p.relative_to(ROOT).parts
    )
    assert _loaded_by(modules, ("ecu_fdi.core", "ecu_fdi.shell")) == []
