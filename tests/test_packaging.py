"""What a user installs: the license pyproject.toml declares, the lock file that fixes the tested
versions (deploy/setup.sh and the image install with it), the image's layers and user, and what
the build context leaves out."""
import fnmatch
import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
LOCK = ROOT / "requirements.lock"
DOCKERFILE = ROOT / "deploy" / "Dockerfile"

# SPDX id -> lines the license's standard text holds
LICENSE_TEXTS = {
    "Apache-2.0": ("Apache License", "Version 2.0, January 2004", "http://www.apache.org/licenses/",
                   "TERMS AND CONDITIONS FOR USE, REPRODUCTION, AND DISTRIBUTION",
                   "9. Accepting Warranty or Additional Liability.", "END OF TERMS AND CONDITIONS",
                   "APPENDIX: How to apply the Apache License to your work."),
}


def normalize(name: str) -> str:
    """PEP 503: dm_control, dm-control and DM.Control are one project."""
    return re.sub(r"[-_.]+", "-", name).lower()


def lock_pins() -> dict[str, str]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)", line)
        assert m, f"requirements.lock: {line!r} is not NAME==VERSION"
        assert normalize(m.group(1)) not in pins, f"requirements.lock: {m.group(1)} twice"
        pins[normalize(m.group(1))] = m.group(2)
    return pins


def instructions(text: str) -> list[tuple[str, str]]:
    """The Dockerfile's instructions as (KEYWORD, arguments): continuation lines joined, comments
    and heredoc bodies left out."""
    out, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        line = lines[i]
        i += 1
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        while line.endswith("\\") and i < len(lines):
            line = line[:-1] + " " + lines[i].strip()
            i += 1
        keyword, _, args = line.strip().partition(" ")
        out.append((keyword.upper(), args.strip()))
        heredoc = re.search(r"<<-?'?\"?(\w+)", args)
        if heredoc:
            while i < len(lines) and lines[i].strip() != heredoc.group(1):
                i += 1
            i += 1
    return out


# ----------------------------------------------------------------------------- license
def test_license_file_is_the_license_pyproject_declares():
    spdx = PYPROJECT["project"]["license"]["text"]
    assert spdx in LICENSE_TEXTS, f"no standard text known for {spdx}"
    text = (ROOT / "LICENSE").read_text()
    for line in LICENSE_TEXTS[spdx]:
        assert line in text, line
    assert text.splitlines()[0].startswith("Copyright ") and "The SelfDreamer authors" in text.splitlines()[0]
    assert len(text) > 10000                       # the whole text, not a summary


# ----------------------------------------------------------------------------- the lock file
def test_lock_pins_every_dependency_at_a_version_pyproject_allows():
    from packaging.requirements import Requirement
    pins = lock_pins()
    deps = PYPROJECT["project"]["dependencies"] + PYPROJECT["project"]["optional-dependencies"]["test"]
    for spec in deps:
        req = Requirement(spec)
        name = normalize(req.name)
        assert name in pins, f"requirements.lock does not pin {req.name}"
        assert req.specifier.contains(pins[name], prereleases=True), f"{name}=={pins[name]} is not {spec}"
    assert pins["torch"] == "2.13.0"               # no +cpu: the CUDA build of a GPU machine matches too
    assert all("+" not in v for v in pins.values()), "local version labels only match one build"
    assert normalize(PYPROJECT["project"]["name"]) not in pins


def test_setup_script_installs_with_the_lock_and_the_cpu_index():
    text = (ROOT / "deploy" / "setup.sh").read_text()
    assert "requirements.lock" in text and "-c .venv/constraints.txt" in text
    assert 'torch==${TORCH_VERSION:-2.13.0}' in text
    assert "https://download.pytorch.org/whl/cpu" in text and "nvidia-smi" in text
    assert "--extra-index-url" in text


# ----------------------------------------------------------------------------- the image
def test_dockerfile_installs_the_dependencies_before_it_copies_the_code():
    steps = instructions(DOCKERFILE.read_text())
    copies = [(i, args) for i, (kw, args) in enumerate(steps) if kw == "COPY"]
    deps_copy = next(i for i, args in copies if "requirements.lock" in args.split())
    assert set(steps[deps_copy][1].split()[:-1]) == {"pyproject.toml", "setup.py", "requirements.lock"}
    deps_install = next(i for i, (kw, args) in enumerate(steps) if kw == "RUN" and "pip install" in args)
    assert deps_copy < deps_install, "the dependency layer needs only the dependency files"
    assert "-c /tmp/constraints.txt" in steps[deps_install][1] and "requirements.lock" in steps[deps_install][1]
    assert "download.pytorch.org/whl/cpu" in DOCKERFILE.read_text()
    code = [i for i, args in copies if args.split()[0] in ("protocol", "common", "edge", "cloud", "deploy",
                                                           "benchmarks", "README.md")]
    assert code and min(code) > deps_install
    project_install = next(i for i, (kw, args) in enumerate(steps) if kw == "RUN" and "pip install" in args
                           and i > max(code))
    assert "--no-deps" in steps[project_install][1]


def test_dockerfile_ends_as_a_non_root_user():
    steps = instructions(DOCKERFILE.read_text())
    assert steps[-1][0] == "USER", f"the last instruction is {steps[-1]}"
    user = steps[-1][1].split(":")[0]
    assert user not in ("root", "0", "")
    assert any(kw == "RUN" and "useradd" in args and "1000" in args for kw, args in steps)


def test_dockerignore_keeps_the_environment_and_runs_out_and_the_sources_in():
    patterns = [l.strip() for l in (ROOT / ".dockerignore").read_text().splitlines()
                if l.strip() and not l.startswith("#")]

    def ignored(path: str) -> bool:
        """Docker's rules, near enough: a pattern matches from the context's root (`**/` at any
        depth), and a matched folder takes everything under it."""
        parts = path.split("/")
        prefixes = ["/".join(parts[:k]) for k in range(1, len(parts) + 1)]
        return any(any(fnmatch.fnmatch(part, p[3:]) for part in parts) if p.startswith("**/")
                   else any(fnmatch.fnmatch(prefix, p) for prefix in prefixes) for p in patterns)

    for path in (".venv/bin/python", "runs/local/report.html", ".git/HEAD", "cloud/__pycache__/x.pyc",
                 "edge/x.pyc", ".pytest_cache/v", "selfdreamer.egg-info/PKG-INFO"):
        assert ignored(path), path
    copied = [a for kw, args in instructions(DOCKERFILE.read_text()) if kw == "COPY" and "<<" not in args
              for a in args.split()[:-1] if not a.startswith("--")]
    assert "requirements.lock" in copied and "protocol" in copied
    for path in copied:
        assert (ROOT / path).exists(), path
        assert not ignored(path), f".dockerignore leaves out {path}, which the Dockerfile copies"
