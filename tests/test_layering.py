"""The layering of the packages, read statically: every import of every module, those inside functions too.

- `protocol` depends on nothing of ours; each server on `protocol` alone; `agent_client` on `protocol` alone
  (it talks to the servers over sockets only, and never imports torch: `test_agent_units` checks that at run
  time too).
- The research wing (`activenav_research`) may import the product; the product never imports the wing.
- No module imports another package's private names (`_name`, or a name inside a `_module`).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WING = "activenav_research"
# what each package of ours may import of the others
ALLOWED = {
    "protocol": set(),
    "simulator_server": {"protocol"},
    "prediction_server": {"protocol"},
    "agent_client": {"protocol"},
    WING: {"protocol", "simulator_server", "prediction_server", "agent_client"},
}


def imports(path: Path) -> list[tuple[int, str, list[str]]]:
    """Every absolute import in the module at `path`: (line, module, names imported from it)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module, [alias.name for alias in node.names]))
    return found


def modules(package: str) -> list[Path]:
    """The package's modules."""
    return sorted((ROOT / package).rglob("*.py"))


def violations(package: str) -> list[str]:
    """Where the modules of `package` break the layering, one line each."""
    bad = []
    for path in modules(package):
        where = path.relative_to(ROOT)
        for line, module, names in imports(path):
            top = module.split(".")[0]
            if top not in ALLOWED or top == package:
                continue
            if top not in ALLOWED[package]:
                bad.append(f"{where}:{line}: {package} imports {module}")
            private = [n for n in names if n.startswith("_")]
            private += [part for part in module.split(".")[1:] if part.startswith("_") and part != "__init__"]
            if private:
                bad.append(f"{where}:{line}: {package} imports private {module} {private}")
    return bad


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_what_its_layer_allows(package: str) -> None:
    assert modules(package), f"no modules found for {package}"
    assert violations(package) == []


def test_the_checker_sees_imports_inside_functions(tmp_path: Path) -> None:
    # the violations of before were lazy imports inside functions, which a sys.modules check misses
    module = tmp_path / "lazy.py"
    module.write_text("def f():\n    from agent_client.lockstep import _Slot\n    import activenav_research.cli\n")
    found = imports(module)
    assert (2, "agent_client.lockstep", ["_Slot"]) in found
    assert (3, "activenav_research.cli", []) in found


def test_the_wing_has_its_console_script_and_is_packaged() -> None:
    text = (ROOT / "pyproject.toml").read_text()
    assert 'activenav-research = "activenav_research.cli:main"' in text
    assert '"activenav_research*"' in text
