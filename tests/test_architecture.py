"""Architecture rules that keep the diagnoser deployable against real sensors."""

import ast
import subprocess
import sys
from pathlib import Path

import ecu_fdi

PKG = Path(ecu_fdi.__file__).parent


def test_ecu_fdi_never_imports_plant_sim_statically():
    offenders = []
    for path in PKG.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] == "plant_sim"]
    assert not offenders


def test_importing_every_ecu_fdi_module_loads_no_plant_code():
    modules = sorted(f"ecu_fdi.{p.stem}" for p in PKG.glob("*.py") if p.stem != "__init__")
    code = "import sys\n" + "".join(f"import {m}\n" for m in modules) + "print(any(k.split('.')[0] == 'plant_sim' for k in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
