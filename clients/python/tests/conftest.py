"""A real `lanet serve` for the tests: the release binary (`LANET_BIN`, default
`target/release/lanet` of the repository) with the shipped model, on free loopback ports."""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path
from typing import Iterator

import pytest

import lanet_client

REPO = Path(__file__).resolve().parents[3]
DATA = REPO / "tests" / "data"
#: How long the server may take to load the model and run its warm-up forward.
START_TIMEOUT_S = 120.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, addr: str, metrics_addr: str, process: subprocess.Popen[bytes]) -> None:
        self.addr = addr
        self.metrics_addr = metrics_addr
        self.process = process


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    binary = Path(os.environ.get("LANET_BIN", REPO / "target" / "release" / "lanet"))
    if not binary.is_file():
        pytest.fail(f"{binary}: no lanet binary (cargo build --release, or set LANET_BIN)")
    model = REPO / "models" / "lanet-small"
    if not (model / "model.safetensors").is_file():
        pytest.fail(f"{model}: the shipped model is missing")
    addr = f"127.0.0.1:{free_port()}"
    metrics_addr = f"127.0.0.1:{free_port()}"
    log = tmp_path_factory.mktemp("serve") / "serve.log"
    env = dict(os.environ, RAYON_NUM_THREADS=os.environ.get("RAYON_NUM_THREADS", "2"))
    with open(log, "wb") as out:
        process = subprocess.Popen(
            [
                str(binary),
                "serve",
                "--model",
                str(model),
                "--addr",
                addr,
                "--metrics-addr",
                metrics_addr,
                # Small enough that a test can make the server forget a map.
                "--map-store-capacity",
                "2",
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
        )
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        with lanet_client.Client(addr, timeout=2) as client:
            while True:
                if process.poll() is not None:
                    pytest.fail(f"lanet serve exited with {process.returncode}:\n{log.read_text()}")
                try:
                    client.model_info()
                    break
                except lanet_client.LanetError:
                    if time.monotonic() > deadline:
                        pytest.fail(f"lanet serve did not answer in {START_TIMEOUT_S} s:\n{log.read_text()}")
                    time.sleep(0.2)
        yield Server(addr, metrics_addr, process)
    finally:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


@pytest.fixture()
def client(server: Server) -> Iterator[lanet_client.Client]:
    with lanet_client.Client(server.addr, timeout=30) as c:
        yield c


def recorded_scenes() -> list[Path]:
    scenes = sorted((DATA / "recorded").glob("*.pb"))
    assert scenes, f"{DATA / 'recorded'}: no recorded scenes"
    return scenes
