"""The container image's Python layer, built the way the Dockerfile says, on this machine (which has
no container engine): the build context is the repository less .dockerignore; each stage's COPY and
RUN lines are carried out in a folder standing for that stage's root, with the image's pip and
python being a fresh virtual environment's; then the image's CMD serves PostgreSQL and answers
/readyz, as the HEALTHCHECK asks. docker-compose.yml is validated by `docker-compose config`.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from assetbridge.schemas import __version__
from assetbridge.server.embedded import free_port, stop_process
from tests.support.stores import IN_CI, make_database_url

ROOT = Path(__file__).resolve().parents[1]


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    lines, joined = [], ""
    for raw in path.read_text().splitlines():
        if not joined and (not raw.strip() or raw.lstrip().startswith("#")):
            continue
        if raw.rstrip().endswith("\\"):
            joined += raw.rstrip()[:-1] + " "
            continue
        lines.append(joined + raw)
        joined = ""
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1].strip()) for line in lines]


def _pattern(glob: str) -> re.Pattern[str]:
    out, i = "", 0
    while i < len(glob):
        if glob.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif glob[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif glob[i] == "?":
            out, i = out + "[^/]", i + 1
        else:
            out, i = out + re.escape(glob[i]), i + 1
    return re.compile(out)


def build_context(destination: Path) -> Path:
    """The repository as `docker build` would send it: less what .dockerignore names (a pattern
    leaves out a path, and everything under it, when it matches the path or one of its parents)."""
    patterns = [
        _pattern(line.strip().strip("/"))
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]

    def ignored(relative: str) -> bool:
        parts = relative.split("/")
        return any(p.fullmatch("/".join(parts[: i + 1])) for p in patterns for i in range(len(parts)))

    for directory, folders, files in os.walk(ROOT):
        here = Path(directory).relative_to(ROOT).as_posix()
        here = "" if here == "." else here + "/"
        folders[:] = [f for f in folders if not ignored(here + f)]
        for name in files:
            if not ignored(here + name):
                target = destination / (here + name)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(Path(directory) / name, target)
    return destination


@dataclass
class Stage:
    root: Path
    workdir: str = "/"
    env: dict[str, str] = field(default_factory=dict)
    user: str = "root"
    cmd: list[str] = field(default_factory=list)
    healthcheck: str = ""

    def inside(self, path: str) -> Path:
        absolute = path if path.startswith("/") else f"{self.workdir.rstrip('/')}/{path}"
        return self.root / absolute.lstrip("/")


def _image_paths(steps: list[tuple[str, str]]) -> set[str]:
    """The absolute paths the Dockerfile makes or copies between stages (WORKDIRs, COPY sources and
    destinations): a RUN line's mention of one means the folder inside the stage's root."""
    paths = set()
    for kind, args in steps:
        if kind == "WORKDIR":
            paths.add(args)
        elif kind == "COPY":
            paths |= {word for word in shlex.split(args) if word.startswith("/")}
    return {p.rstrip("/") for p in paths} - {""}


def carry_out(dockerfile: Path, context: Path, roots: Path, venv: Path) -> Stage:
    """Carries out the Dockerfile's stages; returns the last. RUN lines run in bash with absolute
    paths of the stage's own folders (its WORKDIR and COPY destinations) inside its root, and the
    image's pip and python being the virtual environment's."""
    steps = instructions(dockerfile)
    made = _image_paths(steps)
    stages: dict[str, Stage] = {}
    stage: Stage | None = None
    for kind, args in steps:
        if kind == "FROM":
            name = args.split()[-1] if " AS " in args.upper() else str(len(stages))
            stage = stages.setdefault(name, Stage(roots / f"stage-{len(stages)}"))
            stage.root.mkdir(parents=True)
            continue
        assert stage is not None, "a Dockerfile starts with FROM"
        if kind == "WORKDIR":
            stage.workdir = args
            stage.inside(args).mkdir(parents=True, exist_ok=True)
        elif kind == "COPY":
            words = shlex.split(args)
            source_root = context
            if words[0].startswith("--from="):
                source_root = stages[words.pop(0).split("=", 1)[1]].root
            *sources, target = words
            for source in sources:
                origin = source_root / source.lstrip("/")
                if origin.is_dir():
                    shutil.copytree(origin, stage.inside(target), dirs_exist_ok=True)
                else:
                    stage.inside(target).mkdir(parents=True, exist_ok=True)
                    shutil.copy2(origin, stage.inside(target) / origin.name)
        elif kind == "RUN":
            command = args
            for folder in sorted(made, key=len, reverse=True):
                command = re.sub(rf"(?<![\w./-]){re.escape(folder)}(?=[/\s\"']|$)", str(stage.inside(folder)), command)
            if command.startswith("useradd") or "useradd " in command:
                continue  # the image's user: this machine's own users stay as they are
            env = {**os.environ, **stage.env, "PATH": f"{venv / 'bin'}{os.pathsep}{os.environ['PATH']}"}
            env.pop("PYTHONPATH", None)
            out = subprocess.run(
                ["bash", "-c", command], cwd=stage.inside(stage.workdir), env=env, capture_output=True, text=True
            )
            assert out.returncode == 0, f"RUN {args}\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}"
        elif kind == "ENV":
            for word in shlex.split(args):
                key, _, value = word.partition("=")
                stage.env[key] = value
        elif kind == "USER":
            stage.user = args
        elif kind == "CMD":
            stage.cmd = shlex.split(args) if not args.startswith("[") else __import__("json").loads(args)
        elif kind == "HEALTHCHECK":
            stage.healthcheck = args
    assert stage is not None
    return stage


@pytest.mark.slow
@pytest.mark.postgres
def test_the_image_builds_from_its_context_and_serves(tmp_path, request):
    image = instructions(ROOT / "Dockerfile")
    assert ("USER", "assetbridge") in image  # not root
    context = build_context(tmp_path / "context")
    assert not (context / ".venv").exists() and not (context / "tests").exists()
    assert (context / "digitnav").is_dir() and (context / "babyai").is_dir()  # what pyproject declares is in

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    final = carry_out(ROOT / "Dockerfile", context, tmp_path / "roots", venv)
    assert final.cmd[:2] == ["assetbridge", "serve"] and "/readyz" in final.healthcheck
    version = subprocess.run([venv / "bin" / "assetbridge", "--version"], capture_output=True, text=True)
    assert version.stdout.strip() == f"assetbridge {__version__}", version.stderr
    no_torch = subprocess.run([venv / "bin" / "python", "-c", "import torch"], capture_output=True)
    assert no_torch.returncode != 0  # the server image carries no torch

    port = free_port()
    url = make_database_url("postgresql", tmp_path, request)
    secrets = tmp_path / "secrets"
    secrets.mkdir()
    (secrets / "database_url").write_text(url + "\n")
    (secrets / "admin_key").write_text("image-admin\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ASSETBRIDGE_", "PYTHON"))}
    env |= final.env | {"ASSETBRIDGE_PORT": str(port), "ASSETBRIDGE_HOST": "127.0.0.1"}
    env |= {"ASSETBRIDGE_DATABASE_URL_FILE": str(secrets / "database_url")}
    env |= {"ASSETBRIDGE_ADMIN_KEY_FILE": str(secrets / "admin_key"), "PATH": f"{venv / 'bin'}:{env['PATH']}"}
    proc = subprocess.Popen(
        final.cmd, env=env, cwd=final.inside(final.workdir), stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, proc.stdout.read().decode(errors="replace")
            try:
                ready = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2)
                if ready.status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the image's server never became ready"
            time.sleep(0.2)
        health = subprocess.run(["python", "-c", *_healthcheck_code(final)], env=env, timeout=10)
        assert health.returncode == 0  # the HEALTHCHECK's own command passes
        keys = httpx.get(f"http://127.0.0.1:{port}/v1/keys", headers={"Authorization": "Bearer image-admin"})
        assert keys.status_code == 200, keys.text
    finally:
        stop_process(proc)


def _healthcheck_code(stage: Stage) -> list[str]:
    command = __import__("json").loads(stage.healthcheck.split("CMD", 1)[1].strip())
    assert command[:2] == ["python", "-c"]
    return command[2:]


def test_compose_file_is_valid(tmp_path):
    tool = shutil.which("docker-compose")
    if tool is None:
        message = "docker-compose (Debian's package) is not installed"
        if IN_CI:
            pytest.fail(message + " (CI=true: .ci/run installs it)")
        pytest.skip(message)
    secrets = tmp_path / "secrets"
    shutil.copy(ROOT / "docker-compose.yml", tmp_path / "docker-compose.yml")
    secrets.mkdir()
    for name in ("db_password", "database_url", "admin_key"):
        (secrets / name).write_text("x\n")
    out = subprocess.run([tool, "config"], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    config = out.stdout
    for needed in ("restart: unless-stopped", "condition: service_healthy", "ASSETBRIDGE_ADMIN_KEY_FILE", "secrets:"):
        assert needed in config, needed
    assert "POSTGRES_PASSWORD:" not in config and "assetbridge:assetbridge@" not in config  # no password in the file
