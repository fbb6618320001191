"""The whole stack on one machine as real processes: `dash_jax.deploy.sitl` and the
deploy loop, talking MAVLink over UDP on loopback (free ports), for tests, benchmarks and
the README's SITL run.

    run = stack.run(folder, deploy={"task": {"duration_s": 5.0}}, sitl=["--leg-sensor"])
    run.deploy_code, run.deploy_log, run.sitl_folder
"""

from __future__ import annotations

import dataclasses
import glob
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib


def free_udp_ports(n: int) -> list[int]:
    """n UDP ports free on loopback now (bound to port 0, then released)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"no TOML form for {v!r}")


def write_config(path: str, sections: dict) -> str:
    """Write {section: {key: value}} as a TOML file (strings, numbers, booleans)."""
    with open(path, "w") as f:
        for section, table in sections.items():
            f.write(f"[{section}]\n")
            for key, value in table.items():
                f.write(f"{key} = {_toml_value(value)}\n")
            f.write("\n")
    return path


@dataclasses.dataclass
class StackRun:
    """What a run left: deploy's exit code and output, its log path (None if it wrote
    none), the emulator's exit code, output and result folder."""

    deploy_code: int
    deploy_output: str
    deploy_log: str | None
    sitl_code: int | None
    sitl_output: str
    sitl_folder: str
    config_path: str


def run(folder: str, deploy: dict | None = None, sitl: list | None = None,
        cache: str | None = None, sitl_duration: float | None = None,
        kill_sitl_after: float | None = None, sigint_after: float | None = None,
        timeout: float = 300.0,
        python: str = sys.executable, pin: bool = True, base: str | None = None) -> StackRun:
    """Start the emulator, then the deploy loop with `deploy` merged into its
    configuration ({section: {key: value}}) over the TOML file `base` (links on free
    ports, the log in folder/logs, the compilation cache `cache`), wait for deploy to
    end, then stop the emulator (SIGTERM) so it writes its files. kill_sitl_after [s
    after the vehicle is armed, as seen in deploy's output]: SIGKILL the emulator then
    (a crashed PX4 link); sigint_after: send deploy SIGINT then (an operator's Ctrl-C).
    pin: on a machine of two or more cores, run the emulator on the last core and deploy
    on the others, as the twin of a separate flight controller (Linux only)."""
    os.makedirs(folder, exist_ok=True)
    px4_port, mocap_port = free_udp_ports(2)
    sections = {}
    if base is not None:
        with open(base, "rb") as f:
            sections = tomllib.load(f)
    sections.setdefault("link", {}).update({"px4": f"udpin:127.0.0.1:{px4_port}",
                                            "mocap": f"udpin:127.0.0.1:{mocap_port}",
                                            "wait_for_vehicle_s": 120.0})
    sections.setdefault("log", {})["folder"] = os.path.join(os.path.abspath(folder), "logs")
    if cache is not None:
        sections.setdefault("controller", {})["compilation_cache"] = os.path.abspath(cache)
    for section, table in (deploy or {}).items():
        sections.setdefault(section, {}).update(table)
    config_path = write_config(os.path.join(folder, "deploy.toml"), sections)
    sitl_folder = os.path.join(folder, "sitl")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if cache is not None:  # the emulator's plant step compiles once too
        env["JAX_COMPILATION_CACHE_DIR"] = os.path.abspath(cache)
    sitl_cmd = [python, "-m", "dash_jax.deploy.sitl", "--px4-url",
                f"udpout:127.0.0.1:{px4_port}", "--mocap-url",
                f"udpout:127.0.0.1:{mocap_port}", "--out", sitl_folder, *(sitl or [])]
    if sitl_duration is not None:
        sitl_cmd += ["--duration", str(sitl_duration)]
    sitl_out = open(os.path.join(folder, "sitl.out"), "w")
    sim_proc = subprocess.Popen(sitl_cmd, stdout=sitl_out, stderr=subprocess.STDOUT, env=env)
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    deploy_out_path = os.path.join(folder, "deploy.out")
    with open(deploy_out_path, "w") as deploy_out:
        dep = subprocess.Popen([python, "-m", "dash_jax.cli", "deploy", "--config",
                                config_path], stdout=deploy_out, stderr=subprocess.STDOUT,
                               env=env)
        if pin and len(cores) >= 2:
            # the emulator stands for another computer: give it a core of its own
            os.sched_setaffinity(sim_proc.pid, {cores[-1]})
            os.sched_setaffinity(dep.pid, set(cores[:-1]))
        start, armed_at = time.monotonic(), None
        try:
            while dep.poll() is None:
                if time.monotonic() - start > timeout:
                    dep.send_signal(signal.SIGINT)
                    dep.wait(30)
                    break
                if armed_at is None and (kill_sitl_after, sigint_after) != (None, None):
                    with open(deploy_out_path) as f:
                        if "deploy: armed" in f.read():
                            armed_at = time.monotonic()
                elif armed_at is not None:
                    since = time.monotonic() - armed_at
                    if (kill_sitl_after is not None and since >= kill_sitl_after
                            and sim_proc.poll() is None):
                        sim_proc.kill()
                    if sigint_after is not None and since >= sigint_after:
                        dep.send_signal(signal.SIGINT)
                        sigint_after = None
                time.sleep(0.05)
        finally:
            if dep.poll() is None:
                dep.kill()
            if sim_proc.poll() is None:
                sim_proc.send_signal(signal.SIGTERM)
                try:
                    sim_proc.wait(30)
                except subprocess.TimeoutExpired:
                    sim_proc.kill()
            sitl_out.close()
    logs = sorted(glob.glob(os.path.join(folder, "logs", "*.jsonl")))
    with open(deploy_out_path) as f:
        deploy_text = f.read()
    with open(os.path.join(folder, "sitl.out")) as f:
        sitl_text = f.read()
    return StackRun(dep.returncode, deploy_text, logs[-1] if logs else None,
                    sim_proc.returncode, sitl_text, sitl_folder, config_path)


__all__ = ["free_udp_ports", "write_config", "StackRun", "run"]
