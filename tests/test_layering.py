"""The layers of README.md's "Layout", enforced: walk every module's imports and fail on a forbidden
edge (protocol <- common <- edge, cloud <- deploy, benchmarks; edge and cloud never import each
other), and keep the rules that several layers share written once."""
import ast
import pathlib
import re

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
MASKING_MODULE = ROOT / "protocol" / "masking.py"   # the one module that writes the masking rule
FSUTIL_MODULE = ROOT / "common" / "fsutil.py"       # the one module that fsyncs a directory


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


def _sources():
    for layer, path in _modules():
        yield path, path.read_text()


def test_the_masking_rule_is_written_once():
    # `(i - phase) % period`, `x % P == 0` and the like: only protocol/masking.py may compute it;
    # the edge env, the episode recorder, the wire checks and the replay call it.
    rule = re.compile(r"%\s*(self\.|m\.|chunk\.|meta\.)?(period|mask_period)\b")
    bad = [f"{p.relative_to(ROOT)}:{n}" for p, text in _sources() if p != MASKING_MODULE
           for n, line in enumerate(text.splitlines(), 1)
           if rule.search(line.split("#")[0]) and '"' not in line and "'" not in line]
    assert not bad, f"the masking rule written outside protocol/masking.py: {bad}"
    assert not (ROOT / "edge" / "masking.py").exists()


def test_directories_are_fsynced_by_one_helper():
    bad = [str(p.relative_to(ROOT)) for p, text in _sources()
           if p != FSUTIL_MODULE and ("def _fsync_dir" in text or "O_DIRECTORY" in text)]
    assert not bad, f"use selfdreamer.common.fsutil.fsync_dir / atomic_write instead: {bad}"


def test_checker_catches_a_forbidden_import(tmp_path, monkeypatch):
    # The walk itself must see a violation, or the tests above could pass on nothing.
    fake = ROOT / "edge" / "_layering_probe.py"
    fake.write_text("from selfdreamer.cloud import replay\nfrom .. import cloud\nimport zenoh\n")
    try:
        found = [n for n, _ in _imports(fake, "edge")]
    finally:
        fake.unlink()
    assert found == ["selfdreamer.cloud.replay", "selfdreamer.cloud", "zenoh"], found


TEST_DOUBLES = ("selfdreamer.protocol.testing",)   # modules of test doubles (and tests/ itself)


def _is_test_double(name: str) -> bool:
    return name.split(".")[0] == "tests" or any(name == m or name.startswith(m + ".") for m in TEST_DOUBLES)


def test_no_production_module_imports_a_test_double():
    # FakeNetwork and its kind live in protocol/testing.py for tests; a production path that
    # imported them would run on an in-process network without anyone noticing.
    bad = [f"{p.relative_to(ROOT)}:{line} {name}" for layer, p in _modules() for name, line in _imports(p, layer)
           if _is_test_double(name) and p.relative_to(ROOT).as_posix() != "protocol/testing.py"]
    assert not bad, f"production modules import test doubles: {bad}"
    for module in TEST_DOUBLES:       # the check names modules that exist
        assert (ROOT / pathlib.Path(*module.split(".")[1:])).with_suffix(".py").is_file(), module


def test_checker_sees_an_imported_test_double():
    probe = ROOT / "protocol" / "_layering_probe.py"
    probe.write_text("from .testing import FakeNetwork\nfrom selfdreamer.protocol import testing\n"
                     "import tests.fake_stack\n")
    try:
        found = [n for n, _ in _imports(probe, "protocol")]
    finally:
        probe.unlink()
    assert found == ["selfdreamer.protocol.testing.FakeNetwork", "selfdreamer.protocol.testing", "tests.fake_stack"]
    assert all(_is_test_double(n) for n in found), found
    assert not _is_test_double("selfdreamer.protocol.transport_api")


MAX_PROJECT_IMPORTS = 12      # a cloud/ module that needs more is doing more than one thing


def _project_module(name: str) -> str | None:
    """The selfdreamer module an import name refers to (`from x import y`: x.y when y is a module)."""
    parts = name.split(".")
    if parts[0] != "selfdreamer" or len(parts) < 2:
        return None
    rel = pathlib.Path(*parts[1:])
    if (ROOT / rel).with_suffix(".py").is_file() or (ROOT / rel / "__init__.py").is_file():
        return name
    return ".".join(parts[:-1])


def test_no_cloud_module_imports_more_than_twelve_project_modules():
    counts = {p.relative_to(ROOT).as_posix(): {_project_module(n) for n, _ in _imports(p, layer)} - {None}
              for layer, p in _modules() if layer == "cloud"}
    bad = {p: sorted(m) for p, m in counts.items() if len(m) > MAX_PROJECT_IMPORTS}
    assert not bad, f"cloud modules importing more than {MAX_PROJECT_IMPORTS} project modules: {bad}"
    assert len(counts["cloud/cli.py"]) >= 5              # the count sees relative and lazy imports
