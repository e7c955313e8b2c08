"""A real S3-compatible server for tests: moto's server mode (``python -m moto.server``) as a subprocess on
127.0.0.1, spoken to over HTTP by s3fs/aiobotocore exactly as a real endpoint would be (no client mocks).

moto keeps its buckets in the server's memory: they vanish when the process ends.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass



@dataclass
class S3Server:
    endpoint_url: str
    process: subprocess.Popen
    key: str = "testing"
    secret: str = "testing"
    region: str = "us-east-1"

    @property
    def storage_options(self) -> dict:
        """What a user passes with ``--storage-option``: endpoint and credentials."""
        return {"endpoint_url": self.endpoint_url, "key": self.key, "secret": self.secret}

    @property
    def env(self) -> dict:
        """The same through the AWS SDK's standard environment variables."""
        return {"AWS_ENDPOINT_URL": self.endpoint_url, "AWS_ACCESS_KEY_ID": self.key,
                "AWS_SECRET_ACCESS_KEY": self.secret, "AWS_DEFAULT_REGION": self.region}

    def cli_options(self) -> list[str]:
        return [a for k, v in self.storage_options.items() for a in ("--storage-option", f"{k}={v}")]

    def filesystem(self):
        import s3fs

        return s3fs.S3FileSystem(**self.storage_options, use_listings_cache=False, skip_instance_cache=True)

    def make_bucket(self, name: str) -> str:
        self.filesystem().mkdir(name)
        return name

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def _die_with_parent() -> None:
    """In the server's process: end with the process that started it, even if that one is killed (Linux)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def start_s3_server(timeout: float = 30.0) -> S3Server:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # The server logs a line per request: to a file, never to a pipe nobody drains (a full pipe blocks the
    # server's request threads).
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=log, preexec_fn=_die_with_parent)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            log.seek(0)
            raise RuntimeError(f"moto server exited: {log.read().decode()[-2000:]}")
        try:
            urllib.request.urlopen(f"{url}/moto-api/", timeout=1)
            break
        except OSError:
            if time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"moto server did not answer on {url} within {timeout} s") from None
            time.sleep(0.1)
    return S3Server(url, proc)
