"""docker/: the compose file parses and wires redis/api/worker; the Dockerfile is well formed; and the commands the
image and compose file run work as-is on this host (no container engine needed)."""

from __future__ import annotations

import glob
import json
import os
import shlex
import subprocess
import sys
import time

import yaml

from svc_helpers import ROOT, free_port, tiny_scene

DOCKER = ROOT / "docker"


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of docker/Dockerfile, continuation lines joined, comments dropped."""
    out, buf = [], ""
    for line in (DOCKER / "Dockerfile").read_text().splitlines():
        s = line.strip()
        if not buf and (not s or s.startswith("#")):
            continue
        if s.endswith("\\"):
            buf += s[:-1] + " "
            continue
        buf += s
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    assert not buf, "dangling line continuation"
    return out


def exec_form(args: str) -> list[str]:
    v = json.loads(args)
    assert isinstance(v, list) and all(isinstance(a, str) for a in v), args
    return v


def compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def test_dockerfile_well_formed():
    ins = dockerfile_instructions()
    known = {"FROM", "RUN", "CMD", "LABEL", "EXPOSE", "ENV", "ADD", "COPY", "ENTRYPOINT", "VOLUME", "USER",
             "WORKDIR", "ARG", "ONBUILD", "STOPSIGNAL", "HEALTHCHECK", "SHELL"}
    assert ins[0][0] == "FROM" and all(i in known for i, _ in ins), ins
    stages = [k for k, (i, _) in enumerate(ins) if i == "FROM"]
    final = ins[stages[-1]:]
    assert "slim" in ins[stages[-1]][1]
    assert "pip install --no-cache-dir ." in " ".join(a for i, a in ins if i == "RUN")
    users = [a for i, a in final if i == "USER"]
    assert users and users[-1] not in ("root", "0"), "the image must run as a non-root user"
    assert not any("[test" in a or "[bench" in a for _, a in ins), "runtime dependencies only"
    for i, a in ins:  # every COPY source (outside --from=) exists in the build context (the repository root)
        if i == "COPY" and not a.startswith("--from"):
            *srcs, _dest = shlex.split(a)
            for src in srcs:
                if src not in ("README*",):
                    assert glob.glob(str(ROOT / src)), f"COPY {src}: not in the repository"
    hc = [a for i, a in final if i == "HEALTHCHECK"]
    assert len(hc) == 1 and "/healthz" in hc[0] and " CMD " in f" {hc[0]} "
    exec_form(hc[0].split(" CMD ", 1)[1])
    assert exec_form([a for i, a in final if i == "ENTRYPOINT"][-1]) == ["tessera"]
    exec_form([a for i, a in final if i == "CMD"][-1])


def test_compose_file_wires_redis_api_workers():
    c = compose()
    svc = c["services"]
    assert set(svc) >= {"redis", "api", "worker"}
    redis = svc["redis"]
    assert redis["image"].startswith("redis:7")
    cmd = redis["command"]
    assert cmd[cmd.index("--appendonly") + 1] == "yes"
    assert any(v.endswith(":/data") for v in redis["volumes"]) and set(c["volumes"]) >= {v.split(":")[0] for v in redis["volumes"]}
    api, worker = svc["api"], svc["worker"]
    assert api["command"][:1] == ["serve"] and "--broker" in api["command"] and "0.0.0.0" in api["command"]
    assert api["command"][api["command"].index("--workers") + 1] == "0"
    assert api["command"][api["command"].index("--broker") + 1] == "redis://redis:6379/0"
    assert api["build"]["dockerfile"] == "docker/Dockerfile" and (DOCKER / api["build"]["context"] / "pyproject.toml").is_file()
    assert worker["command"][:1] == ["worker"]
    assert worker["command"][worker["command"].index("--broker") + 1] == "redis://redis:6379/0"
    assert worker["deploy"]["replicas"] == 2 and "ports" not in worker  # so `--scale worker=N` works
    assert worker["image"] == api["image"]
    assert worker["depends_on"]["redis"]["condition"] == "service_healthy"


def _local(cmd: list[str], redis_url: str, port: int) -> list[str]:
    """A compose command with the broker and port of this test (everything else as written)."""
    out = [a.replace("redis://redis:6379/0", redis_url) for a in cmd]
    if "--port" in out:
        out[out.index("--port") + 1] = str(port)
    if "--host" in out:
        out[out.index("--host") + 1] = "127.0.0.1"  # a shared test machine: do not listen on every interface
    return out


def test_image_and_compose_commands_run_on_the_host(tmp_path, redis_server):
    import httpx

    redis_server.flush()
    env = {k: v for k, v in os.environ.items() if not k.startswith("TESSERA_")}
    env.update({"PYTHONPATH": str(ROOT), "NUMBA_NUM_THREADS": "1", "TESSERA_LEASE_SECONDS": "4"})
    tessera = [sys.executable, "-m", "service.cli"]
    ins = dockerfile_instructions()
    image_cmd = exec_form([a for i, a in ins if i == "CMD"][-1])
    for cmd in (image_cmd, compose()["services"]["api"]["command"], compose()["services"]["worker"]["command"]):
        p = subprocess.run(tessera + cmd + ["--help"], env=env, cwd=str(tmp_path), capture_output=True, text=True,
                           timeout=60)
        assert p.returncode == 0, p.stderr
    port = free_port()
    c = compose()["services"]
    procs = []
    try:
        for name, cmd in (("api", c["api"]["command"]), ("worker", c["worker"]["command"])):
            d = tmp_path / name
            d.mkdir()
            log = open(d / "log", "ab")
            procs.append(subprocess.Popen(tessera + _local(cmd, redis_server.url, port),
                                          env={**env, "TESSERA_DATA_DIR": str(d), **c[name].get("environment", {})},
                                          cwd=str(d), stdout=log, stderr=subprocess.STDOUT))
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        hc = [a for i, a in ins if i == "HEALTHCHECK"][0].split(" CMD ", 1)[1]
        check = exec_form(hc)
        assert check[0] == "python"
        assert subprocess.run([sys.executable, *check[1:]], env={**env, "TESSERA_PORT": str(port)},
                              timeout=30).returncode == 0
        jid = httpx.post(base + "/v1/jobs", json={"scene": tiny_scene(16, 16)}, timeout=30).json()["id"]
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            job = httpx.get(f"{base}/v1/jobs/{jid}", timeout=10).json()
            if job["status"] in ("done", "failed", "cancelled"):
                break
            time.sleep(0.1)
        assert job["status"] == "done", job
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
    assert subprocess.run([sys.executable, *check[1:]], env={**env, "TESSERA_PORT": str(port)},
                          timeout=30).returncode != 0  # and the check fails when the API is down
