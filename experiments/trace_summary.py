"""Summarise a profiler trace: the kernels (or host ops) that took the time, per call.

    python -m experiments.bench infer --trace runs/trace/infer        # write a trace
    python -m experiments.trace_summary runs/trace/infer --calls 1    # read it

Reads the `perfetto_trace.json.gz` that `jax.profiler.trace(..., create_perfetto_trace=True)`
writes (the newest one under DIR, or the file itself), keeps the complete events of the
processes whose name contains `--process` (default "/device:", the accelerators; "/host:CPU"
for a CPU run), and prints, per event name, its count and time divided by `--calls`, with
every thread's busy time and span. The trace covers the whole run, compiles and warm-up calls
included, so `--calls` should count every call of the program of interest in it, or the run
should be traced around those calls alone.
"""

import collections
import dataclasses
import glob
import gzip
import json
import os

import tyro


@dataclasses.dataclass(frozen=True)
class TraceSummary:
    # A trace file, or a folder `jax.profiler.trace` wrote (its newest trace is read).
    path: tyro.conf.Positional[str]
    calls: int = 1  # divide counts and times by this (calls of the program in the trace)
    process: str = "/device:"  # keep processes whose name contains this
    top: int = 40  # event names printed per thread


def trace_file(path: str) -> str:
    """`path` itself if it is a file, else the newest perfetto_trace.json.gz under it."""
    if os.path.isfile(path):
        return path
    found = glob.glob(os.path.join(path, "**", "perfetto_trace.json.gz"), recursive=True)
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {path!r}")
    return max(found, key=os.path.getmtime)


def summarise(path: str, calls: int = 1, process: str = "/device:") -> dict[str, dict]:
    """{thread name: {"events", "busy_us", "span_us", "names": [(name, count, us), ...]}} over
    the processes whose name contains `process`; counts and times per call, names by time."""
    if calls < 1:
        raise ValueError(f"calls must be >= 1, got {calls}")
    with gzip.open(trace_file(path), "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    names = {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") in ("process_name", "thread_name"):
            key = e["pid"] if e["name"] == "process_name" else (e["pid"], e["tid"])
            names[key] = e["args"]["name"]
    threads = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and process in names.get(e["pid"], ""):
            threads[names.get((e["pid"], e["tid"]), str(e["tid"]))].append(e)
    if not threads:
        kinds = sorted({v for k, v in names.items() if not isinstance(k, tuple)})
        raise ValueError(f"no events of a process matching {process!r}; processes: {kinds}")
    out = {}
    for thread, evs in threads.items():
        per_name = collections.defaultdict(lambda: [0, 0.0])
        for e in evs:
            per_name[e["name"]][0] += 1
            per_name[e["name"]][1] += e.get("dur", 0.0)
        start = min(e["ts"] for e in evs)
        end = max(e["ts"] + e.get("dur", 0.0) for e in evs)
        out[thread] = {
            "events": len(evs) / calls,
            "busy_us": sum(e.get("dur", 0.0) for e in evs) / calls,
            "span_us": (end - start) / calls,
            "names": sorted(
                ((n, c / calls, us / calls) for n, (c, us) in per_name.items()),
                key=lambda row: -row[2],
            ),
        }
    return out


def main(argv: list[str] | None = None) -> None:
    cfg = tyro.cli(TraceSummary, args=argv)
    for thread, s in summarise(cfg.path, cfg.calls, cfg.process).items():
        print(
            f"{thread}: {s['events']:.0f} events, busy {s['busy_us'] / 1e3:.3f} ms, "
            f"span {s['span_us'] / 1e3:.3f} ms (per call)"
        )
        print(f"  {'us/call':>10} {'count':>8}  name")
        for name, count, us in s["names"][: cfg.top]:
            print(f"  {us:10.1f} {count:8.1f}  {name[:100]}")


if __name__ == "__main__":
    main()
