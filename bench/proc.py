"""This process's resident memory from /proc (Linux), with nothing imported: the memory probe
(``memory.py``) reads it before numpy is loaded."""
from __future__ import annotations

import resource


def rss_mb() -> float:
    """Resident memory of this process now (MB), from /proc/self/statm."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB): VmHWM of /proc/self/status.

    (``getrusage``'s ru_maxrss is not used: a child started by a large parent can inherit the
    parent's high-water mark across fork and exec.)
    """
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    raise OSError("no VmHWM in /proc/self/status")


def reset_peak() -> None:
    """Restart the peak (VmHWM) from the memory resident now."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
