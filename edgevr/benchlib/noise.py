"""What else the machine was doing: load average, CPU frequency (where readable), thread settings, and the
CPU share of other processes before, during and after a run; and the verdict "contended" from those and
from the width of the ratio intervals. Every reader degrades to None where /proc or /sys is not there."""

from __future__ import annotations

import glob
import os
import time

CLK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def loadavg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cpu_mhz() -> list[float] | None:
    """Current frequency of each CPU: cpufreq in sysfs, else /proc/cpuinfo's 'cpu MHz' (often the nominal
    frequency in a VM), else None."""
    vals = []
    for f in sorted(glob.glob("/sys/devices/system/cpu/cpu[0-9]*/cpufreq/scaling_cur_freq")):
        try:
            vals.append(int(open(f).read()) / 1000)
        except (OSError, ValueError):
            pass
    if vals:
        return vals
    try:
        with open("/proc/cpuinfo") as f:
            vals = [float(line.split(":")[1]) for line in f if line.startswith("cpu MHz")]
    except (OSError, ValueError):
        return None
    return vals or None


def threads() -> dict:
    out = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    try:
        import sys

        if "torch" in sys.modules:
            import torch

            out.update(torch_intra_op=torch.get_num_threads(), torch_inter_op=torch.get_num_interop_threads())
    except Exception:  # noqa: BLE001  (a broken torch must not break the bench's bookkeeping)
        pass
    return out


def _stat_cpu():
    """(busy, total) jiffies of the whole machine from /proc/stat, and how many CPUs it counts (a container
    may see more CPUs there than it may use)."""
    try:
        with open("/proc/stat") as f:
            lines = f.read().splitlines()
        vals = [int(x) for x in lines[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    n = sum(1 for ln in lines if ln.startswith("cpu") and ln[3:4].isdigit())
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
    return sum(vals) - idle, sum(vals), max(n, 1)


def _own_cpu_s() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _proc_times() -> dict:
    out = {}
    for d in glob.glob("/proc/[0-9]*/stat"):
        try:
            raw = open(d).read()
            name = raw[raw.index("(") + 1:raw.rindex(")")]
            f = raw[raw.rindex(")") + 2:].split()
            out[int(d.split("/")[2])] = (name, (int(f[11]) + int(f[12])) / CLK)
        except (OSError, ValueError, IndexError):
            pass
    return out


class CpuWindow:
    """CPU used by everything but this process (and its children) between start() and stop()."""

    def start(self) -> "CpuWindow":
        self.t, self.stat, self.own = time.perf_counter(), _stat_cpu(), _own_cpu_s()
        return self

    def stop(self) -> dict | None:
        stat, own, wall = _stat_cpu(), _own_cpu_s(), time.perf_counter() - self.t
        if self.stat is None or stat is None or wall <= 0:
            return None
        busy = (stat[0] - self.stat[0]) / CLK
        ours = own - self.own
        cpus = stat[2]
        other = max(0.0, busy - ours) / wall
        return dict(seconds=wall, other_cores=other, other_share=min(1.0, other / cpus), own_cores=ours / wall)


def sample(window_s: float = 1.0) -> dict:
    """One reading: load, frequency, threads, and other processes' CPU over a short idle window (with the
    busiest other processes by name)."""
    snap = dict(time=time.time(), loadavg=loadavg(), cpus=os.cpu_count(), usable_cpus=usable_cpus(),
                cpu_mhz=cpu_mhz(), threads=threads())
    if window_s > 0:
        before = _proc_times()
        w = CpuWindow().start()
        time.sleep(window_s)
        snap["cpu"] = w.stop()
        after = _proc_times()
        me = os.getpid()
        use = sorted(((after[p][1] - before[p][1]) / window_s, after[p][0]) for p in after
                     if p in before and p != me)
        snap["top_other"] = [dict(name=n, cores=round(c, 2)) for c, n in reversed(use[-3:]) if c > 0.01]
    return snap


def assess(before: dict, during: dict | None, after: dict, ratios: dict, target: float = 0.05,
           share_limit: float = 0.25, own_load: bool = False) -> dict:
    """contended: the load average before the run exceeded the usable cores, other processes took more than
    share_limit of the machine before/during/after it, or a ratio's 95 % interval is wider than 2x target.
    own_load: this run's own processes (the memory children) ran in the minute before, so the load average is
    theirs and is not judged (the CPU-share windows still see everyone else). `reasons` lists which; `warning` is
    the one line printed above the table (None when quiet)."""
    cpus = before.get("usable_cpus") or 1
    reasons = []
    load = (before.get("loadavg") or [None])[0]
    if load is not None and load > cpus and not own_load:
        reasons.append(f"load average {load:.1f} on {cpus} cores before the run")
    for name, w in (("before", before.get("cpu") or {}), ("during", during or {}), ("after", after.get("cpu") or {})):
        share = w.get("other_share")
        if share is not None and share > share_limit:
            reasons.append(f"other processes used {w['other_cores']:.1f} cores ({100 * share:.0f} %) {name} the run")
    wide = {k: r["rel_halfwidth"] for k, r in ratios.items() if r.get("rel_halfwidth", 0) > 2 * target}
    for k, hw in wide.items():
        reasons.append(f"{k} 95 % interval is +-{100 * hw:.0f} % (target +-{100 * target:.0f} %)")
    few = [k for k, r in ratios.items() if r.get("n", 0) < 3]
    short = [f"fewer than 3 rounds for {', '.join(few)}: no interval"] if few else []
    notes = ["load average not judged: this run's own memory processes ran just before the rounds"] if (
        own_load and load is not None and load > cpus) else []
    fb, fa = before.get("cpu_mhz"), after.get("cpu_mhz")
    if fb and fa and min(fb + fa) < 0.9 * max(fb + fa):
        notes.append(f"CPU frequency moved between {min(fb + fa):.0f} and {max(fb + fa):.0f} MHz")
    t = before.get("threads") or {}
    if t.get("torch_intra_op") and t["torch_intra_op"] > cpus:
        notes.append(f"torch uses {t['torch_intra_op']} threads on {cpus} usable cores")
    if reasons and t.get("torch_intra_op") and t["torch_intra_op"] >= cpus > 1:
        notes.append(f"torch's {t['torch_intra_op']} threads compete with the other load for {cpus} cores: "
                     f"--threads {cpus - 1} may time the code rather than the contention")
    warning = None
    if reasons:
        warning = "WARNING: contended run, the ratios below are not trustworthy: " + "; ".join(reasons + short)
    elif short:
        warning = "WARNING: too short a run, the ratios below are not trustworthy: " + "; ".join(short)
    return dict(contended=bool(reasons), trustworthy=not (reasons or short), reasons=reasons + short, notes=notes,
                warning=warning)
