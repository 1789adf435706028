"""Shared by the benchmark scripts: which code ran, and on what machine."""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
from typing import Any


def code_version() -> dict[str, Any]:
    """Which mk3s_gym ran: git HEAD, whether mk3s_gym/ had local changes, and a hash of its sources."""
    import mk3s_gym

    pkg = os.path.dirname(os.path.abspath(mk3s_gym.__file__))
    h = hashlib.sha256()
    for name in sorted(os.listdir(pkg)):
        if name.endswith(".py"):
            with open(os.path.join(pkg, name), "rb") as f:
                h.update(name.encode() + b"\0" + f.read())
    info: dict[str, Any] = {"package_dir": pkg, "sources_sha256": h.hexdigest()[:16]}
    try:
        git = ["git", "-C", pkg]
        head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True, timeout=10)
        info["git_head"] = head.stdout.strip()
        st = subprocess.run([*git, "status", "--porcelain", "--", "."], capture_output=True, text=True, timeout=10)
        info["modified"] = [ln[3:] for ln in st.stdout.splitlines()]
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def machine_info(**versions: str) -> dict[str, Any]:
    """CPU, platform, load and the given library versions (name=version)."""
    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "loadavg_1_5_15": list(os.getloadavg()),
        **versions,
    }
