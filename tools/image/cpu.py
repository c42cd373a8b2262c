"""How much CPU the rest of the machine took while the image started, so that its time to ready
is judged only where it means something: a start that shares two cores with other work (training
runs, another test suite) is slower for reasons that are not the image's.

``others_cores``: the machine's busy CPU time over the start (``/proc/stat``) less the
container's own (its cgroup's CPU accounting, v1 or v2), per second of the start.
"""

from __future__ import annotations

import os
from pathlib import Path

BUSY_CORES = 0.5  # others above this on average during the start: the limit is not judged


def machine_busy_s() -> float:
    """CPU seconds the whole machine has been busy since boot (every core)."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    user, nice, system, _idle, _iowait, irq, softirq, steal = map(int, fields[:8])
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def cgroup_cpu_s(pid: int) -> float:
    """CPU seconds used by the cgroup of process ``pid`` (the container's, for its PID 1)."""
    for line in Path(f"/proc/{pid}/cgroup").read_text().splitlines():
        hid, ctrls, path = line.split(":", 2)
        if "cpuacct" in ctrls.split(","):
            for mount in ("cpuacct", "cpu,cpuacct"):
                f = Path(f"/sys/fs/cgroup/{mount}{path}/cpuacct.usage")
                if f.is_file():
                    return int(f.read_text()) / 1e9
        if hid == "0" and (stat := Path(f"/sys/fs/cgroup{path}/cpu.stat")).is_file():
            usec = dict(line.split() for line in stat.read_text().splitlines())["usage_usec"]
            return int(usec) / 1e6
    raise OSError(f"no CPU accounting found for the cgroup of process {pid}")


def others_cores(busy_before_s: float, container_cpu_s: float, seconds: float) -> float:
    """Cores the rest of the machine kept busy on average during ``seconds``."""
    return max(0.0, machine_busy_s() - busy_before_s - container_cpu_s) / max(seconds, 1e-9)
