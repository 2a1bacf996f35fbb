"""The layers of design.md, enforced: walk every module's imports and fail on a forbidden edge."""
import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
LAYERS = ("protocol", "common", "edge", "cloud", "deploy", "benchmarks")
ALLOWED = {
    "protocol": {"protocol"},
    "common": {"common", "protocol"},
    "edge": {"edge", "common", "protocol"},
    "cloud": {"cloud", "common", "protocol"},
    "deploy": set(LAYERS),
    "benchmarks": set(LAYERS),
}
ZENOH_MODULE = ROOT / "protocol" / "transport.py"   # the one module that imports zenoh


def _imports(path: pathlib.Path, layer: str):
    tree = ast.parse(path.read_text(), filename=str(path))
    package = [layer] + list(path.relative_to(ROOT / layer).parent.parts)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:   # relative import: resolve against the module's package
                base = package[: len(package) - node.level + 1]
                module = ".".join(["selfdreamer", *base] + ([node.module] if node.module else []))
            else:
                module = node.module
            for alias in node.names:   # `from selfdreamer import cloud` names the layer in the alias
                yield f"{module}.{alias.name}", node.lineno


def _modules():
    for layer in LAYERS:
        for path in sorted((ROOT / layer).rglob("*.py")):
            yield layer, path


def test_every_layer_exists():
    for layer in LAYERS:
        assert (ROOT / layer / "__init__.py").is_file(), layer


def test_layers_import_only_what_they_may():
    bad = []
    for layer, path in _modules():
        for name, line in _imports(path, layer):
            parts = name.split(".")
            if parts[0] in LAYERS:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports plain {name!r} (use selfdreamer.{name})")
            elif parts[0] == "selfdreamer" and len(parts) > 1 and parts[1] not in ALLOWED[layer]:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {layer} must not import {name}")
    assert not bad, "\n".join(bad)


def test_zenoh_is_imported_by_one_module_only():
    bad = [f"{p.relative_to(ROOT)}:{line}" for layer, p in _modules() for name, line in _imports(p, layer)
           if name.split(".")[0] == "zenoh" and p != ZENOH_MODULE]
    assert not bad, f"zenoh imported outside protocol/transport.py: {bad}"


def test_protocol_has_no_torch():
    bad = [f"{p.relative_to(ROOT)}:{line}" for layer, p in _modules() if layer == "protocol"
           for name, line in _imports(p, layer) if name.split(".")[0] == "torch"]
    assert not bad, bad


def test_edge_never_imports_training_machinery():
    # losses, optimisers and replay live in cloud/, which edge may not import; torch.optim neither
    bad = [f"{p.relative_to(ROOT)}:{line} {name}" for layer, p in _modules() if layer == "edge"
           for name, line in _imports(p, layer) if name.startswith("torch.optim")]
    assert not bad, bad


def test_checker_catches_a_forbidden_import(tmp_path, monkeypatch):
    # The walk itself must see a violation, or the tests above could pass on nothing.
    fake = ROOT / "edge" / "_layering_probe.py"
    fake.write_text("from selfdreamer.cloud import replay\nfrom .. import cloud\nimport zenoh\n")
    try:
        found = [n for n, _ in _imports(fake, "edge")]
    finally:
        fake.unlink()
    assert found == ["selfdreamer.cloud.replay", "selfdreamer.cloud", "zenoh"], found
