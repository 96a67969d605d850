"""What the viewer serves: the dataset, the QA file, the two checkpoints, the LLM, and where it listens.

``serve.py`` fills a :class:`ServeConfig` from the command line; :func:`resolve_dataset` turns the
optional ``version`` / ``drivelm`` into concrete paths the way the training CLI finds them (the only
version folder holding ``sample.json``; the only top-level ``*.json`` naming "drivelm").
"""

from __future__ import annotations

import ipaddress
import os
import socket
from dataclasses import dataclass
from pathlib import Path

from app.cache import DEFAULT_BUDGETS, CacheBudgets

REPO_ROOT = Path(__file__).resolve().parents[1]
DEMO_DATAROOT = REPO_ROOT / "data" / "demo"
CHECKPOINTS = REPO_ROOT / "checkpoints"
DEFAULT_BASELINE = CHECKPOINTS / "baseline"
DEFAULT_DISTILLED = CHECKPOINTS / "distilled"
DEFAULT_HOST = "127.0.0.1"  # loopback: the demo is not meant to be reachable from the network
DEFAULT_PORT = 8080
# viser 1.1.1 has no hook to check a request before its page or websocket is served (the server's
# arguments are host, port, label and verbose; the HTTP and websocket handlers are internal), so the
# viewer cannot ask for an access secret itself. What to do instead, printed with the --host warning:
EXPOSED_ADVICE = (
    "viser has no access control: to show a demo on a LAN, keep the default 127.0.0.1 and let viewers in "
    "through an SSH tunnel (ssh -N -L 8080:127.0.0.1:8080 USER@THIS-MACHINE, then open "
    "http://127.0.0.1:8080) or a reverse proxy that asks for a password over HTTPS and forwards "
    "websockets (see the README)"
)


class ConfigError(ValueError):
    """A command-line value that cannot work; the message says what to fix."""


@dataclass(frozen=True)
class ServeConfig:
    dataroot: Path = DEMO_DATAROOT
    version: str | None = None  # nuScenes version folder; None: the only one under dataroot
    drivelm: Path | None = None  # DriveLM QA file; None: the only *drivelm*.json at the top of dataroot
    baseline: Path = DEFAULT_BASELINE
    distilled: Path = DEFAULT_DISTILLED
    llm: str = "smollm2"  # "smollm2", "tiny", or a local Hugging Face model directory
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    max_new_tokens: int = 32
    caches: CacheBudgets = DEFAULT_BUDGETS  # megabytes of images, encoded samples and history BEVs kept
    queue_size: int = 4  # pending model jobs before questions wait in line
    waiting_line: int = 16  # questions that may wait for a queue slot, in arrival order, before "busy"
    threads: int = 2  # torch CPU threads
    # Decode with the LLM's linears in 4-bit form (model.lm.packed); False: the fp32 path throughout.
    packed: bool = True
    job_timeout_s: float = 300.0  # a model call running longer is given up (see app.qa.QaLimits)
    memory_cap_gb: float = 4.0  # maps whose memory estimate is larger are refused (app.qa.QaLimits)

    @property
    def is_demo(self) -> bool:
        """The default dataroot, which serve.py generates when it is missing."""
        return self.dataroot.resolve() == DEMO_DATAROOT.resolve()


@dataclass(frozen=True)
class DatasetPaths:
    dataroot: Path
    version: str
    drivelm: Path | None  # None: browse without ground-truth QA


def resolve_dataset(dataroot: Path, version: str | None, drivelm: Path | None) -> DatasetPaths:
    """Concrete version and QA file for ``dataroot``; ConfigError naming the option to fix."""
    if not dataroot.exists():
        raise ConfigError(f"--dataroot {dataroot}: no such directory")
    if not dataroot.is_dir():
        raise ConfigError(f"--dataroot {dataroot}: not a directory (pass the folder holding the dataset)")
    # Checked here, or a folder this user cannot list reads as one without any version in it.
    if not os.access(dataroot, os.R_OK | os.X_OK):
        raise ConfigError(f"--dataroot {dataroot}: not readable by this user; fix its permissions")
    if version is None:
        found = sorted(p.name for p in dataroot.iterdir() if (p / "sample.json").is_file())
        if len(found) != 1:
            what = "no folder holding sample.json" if not found else f"several: {', '.join(found)}"
            raise ConfigError(f"--dataroot {dataroot}: {what}; name the nuScenes version with --version")
        version = found[0]
    elif not (dataroot / version / "sample.json").is_file():
        raise ConfigError(f"--version {version}: {dataroot / version} holds no sample.json")
    if drivelm is None:
        candidates = sorted(p for p in dataroot.glob("*.json") if "drivelm" in p.name.lower())
        if len(candidates) > 1:
            names = ", ".join(p.name for p in candidates)
            raise ConfigError(
                f"--dataroot {dataroot}: several DriveLM files ({names}); pick one with --drivelm"
            )
        drivelm = candidates[0] if candidates else None
    elif not drivelm.is_file():
        raise ConfigError(f"--drivelm {drivelm}: no such file")
    return DatasetPaths(dataroot, version, drivelm)


def is_loopback(host: str) -> bool:
    """True when ``host`` only accepts connections from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
        except (OSError, ValueError):
            return False
