"""The package dependency graph points one way: data <- bev <- lm <- config <- assemble <- drive <-
{train, eval, app}.

``model.drive`` (planning metrics and the closed-loop simulator) sits below the three users so that the
evaluation's closed-loop benchmark and the viewer's replay run one simulator, not two.

Read from the source with ``ast`` (every import, also those inside functions), so a shortcut that
would let training, evaluation and the viewer drift apart fails here instead of in review.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# Layer of each package; a module may import only packages of a lower layer or its own.
LAYERS = {
    "model.data": 0,
    "model.bev": 1,
    "model.lm": 2,
    "model.config": 3,
    "model.assemble": 4,
    "model.drive": 5,
    "model.train": 6,
    "model.eval": 6,
    "app": 6,
}


def package_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "app":
        return "app"
    if parts[0] == "model" and len(parts) > 1:
        return f"model.{parts[1]}"
    return None


def imports(path: Path) -> set[str]:
    """Absolute module names imported anywhere in ``path``."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
    return out


def package_edges() -> set[tuple[str, str, str]]:
    """(importing package, imported package, file) for every cross-package import in model/ and app/."""
    edges = set()
    for path in [*REPO.glob("model/**/*.py"), *REPO.glob("app/**/*.py")]:
        rel = path.relative_to(REPO).with_suffix("")
        if rel.parts == ("model", "__init__"):
            continue
        me = package_of(".".join(rel.parts))
        for module in imports(path):
            target = package_of(module)
            if target is not None and target != me:
                edges.add((me, target, str(rel)))
    return edges


def test_every_package_has_a_layer():
    found = [p for p in REPO.glob("model/*") if p.name not in ("__init__.py", "__pycache__")]
    packages = {f"model.{p.stem}" for p in found}
    assert packages <= set(LAYERS), sorted(packages - set(LAYERS))


def test_imports_point_down_the_layers():
    upward = [(f, src, dst) for src, dst, f in package_edges() if LAYERS[dst] >= LAYERS[src]]
    assert not upward, "imports against the dependency direction:\n" + "\n".join(
        f"{f}: {src} imports {dst}" for f, src, dst in sorted(upward)
    )


def test_model_never_imports_the_viewer_and_only_training_imports_training():
    edges = package_edges()
    assert not [e for e in edges if e[1] == "app"], "model/ must not import app/"
    assert not [e for e in edges if e[1] == "model.train" and e[0] != "model.train"]


def test_the_rule_check_sees_a_violation(tmp_path):
    # The checker itself: an upward import in a scratch file is reported.
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from app.models import load_models\n    import model.train.config\n")
    assert {package_of(m) for m in imports(bad)} == {"app", "model.train"}
