"""What the services say about themselves during a run: their Prometheus `/metrics` and
their processes' CPU and memory.

Pure part: `parse` (exposition text to samples, with prometheus_client's parser),
`counter_deltas`, `histogram_deltas` and `gauge_stats`, which know no metric by name, so
a gateway that gains new outcome or reason labels is reported as it is. The shell,
`Watcher`, scrapes every target at the start, every `interval_s` (gauges such as queue
depth and calls in flight are sampled) and at the end, and reads the machine's CPU
(`hoststat`) each time.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import defaultdict
from dataclasses import dataclass, field

from . import hoststat, procstat
from .client import clock

__all__ = ["Samples", "Target", "Watcher", "counter_deltas", "gauge_stats",
           "histogram_deltas", "parse", "process_summary"]

CPU_METRIC, RSS_METRIC = "process_cpu_seconds_total", "process_resident_memory_bytes"


@dataclass
class Samples:
    """One scrape: sample values keyed by (sample name, sorted label pairs), and each
    family's type by family name."""

    values: dict[tuple[str, tuple[tuple[str, str], ...]], float] = field(default_factory=dict)
    types: dict[str, str] = field(default_factory=dict)
    family_of: dict[str, str] = field(default_factory=dict)  # sample name -> family


def parse(text: str) -> Samples:
    from prometheus_client.parser import text_string_to_metric_families

    out = Samples()
    for family in text_string_to_metric_families(text):
        out.types[family.name] = family.type
        for s in family.samples:
            out.values[(s.name, tuple(sorted(s.labels.items())))] = float(s.value)
            out.family_of[s.name] = family.name
    return out


def _key(name: str, labels: tuple[tuple[str, str], ...]) -> str:
    return name + ("{" + ",".join(f"{k}={v}" for k, v in labels) + "}" if labels else "")


def counter_deltas(before: Samples, after: Samples) -> dict[str, float]:
    """Every counter sample that grew during the run (`name{label=value}` -> growth)."""
    out = {}
    for (name, labels), value in sorted(after.values.items()):
        if after.types.get(after.family_of.get(name, "")) != "counter" \
                or name.endswith("_created") or name == CPU_METRIC:
            continue
        grown = value - before.values.get((name, labels), 0.0)
        if grown:
            out[_key(name, labels)] = round(grown, 6)
    return out


def histogram_deltas(before: Samples, after: Samples) -> dict[str, dict]:
    """Per histogram (and label set) what the run added: count, mean and the count in
    each bucket (upper bound -> observations, not cumulative)."""
    grouped: dict[tuple[str, tuple], dict] = defaultdict(dict)
    for (name, labels), value in after.values.items():
        family = after.family_of.get(name, "")
        if after.types.get(family) != "histogram":
            continue
        grown = value - before.values.get((name, labels), 0.0)
        rest = tuple(kv for kv in labels if kv[0] != "le")
        entry = grouped[(family, rest)]
        if name.endswith("_bucket"):
            entry.setdefault("cumulative", []).append((float(dict(labels)["le"]), grown))
        elif name.endswith("_count"):
            entry["count"] = grown
        elif name.endswith("_sum"):
            entry["sum"] = grown
    out = {}
    for (family, rest), entry in sorted(grouped.items()):
        count = entry.get("count", 0.0)
        if not count:
            continue
        buckets, below = {}, 0.0
        for le, cumulative in sorted(entry.get("cumulative", [])):
            if cumulative - below:
                buckets["+Inf" if le == float("inf") else f"{le:g}"] = round(cumulative - below)
            below = cumulative
        out[_key(family, rest)] = {"count": round(count), "mean": entry.get("sum", 0.0) / count,
                                   "buckets": buckets}
    return out


def gauge_stats(scrapes: list[Samples]) -> dict[str, dict]:
    """Per gauge sample seen: max and mean over the scrapes taken during the run."""
    seen: dict[str, list[float]] = defaultdict(list)
    for scrape in scrapes:
        for (name, labels), value in scrape.values.items():
            if scrape.types.get(scrape.family_of.get(name, "")) == "gauge" \
                    and not name.endswith("_created") \
                    and not name.startswith(("process_", "python_")):
                seen[_key(name, labels)].append(value)
    return {key: {"max": max(v), "mean": round(sum(v) / len(v), 3), "samples": len(v)}
            for key, v in sorted(seen.items())}


def process_summary(first: tuple[float, float, int] | None,
                    last: tuple[float, float, int] | None, rss_max: int | None,
                    source: str | None) -> dict:
    """`first`, `last`: (wall time, cpu seconds, rss bytes). CPU as cores used on average
    (cpu seconds / wall seconds)."""
    if first is None or last is None or last[0] <= first[0]:
        return {"source": None, "cpu_cores": None, "cpu_s": None, "rss_mb_max": None}
    cpu = last[1] - first[1]
    rss = max(first[2], last[2], rss_max or 0)
    return {"source": source, "cpu_s": round(cpu, 3),
            "cpu_cores": round(cpu / (last[0] - first[0]), 3),
            "rss_mb_max": round(rss / 2**20, 1)}


@dataclass
class Target:
    """One service watched during a run."""

    name: str  # gateway, rule, mllm (mllm-0, mllm-1, ... for several replicas), ...
    url: str | None  # base URL; None: not watched over HTTP
    pid: int | None = None  # its local process, when known
    children: bool = True  # count its descendants' CPU and memory too (a service's worker
    # processes; not the load test's, whose children are the stack it started)


class Watcher:
    """Scrapes the targets' `/metrics` and samples their processes while a run goes on.

    The texts are kept as they come and parsed after the run, and the HTTP client is made
    and used once (`warm_up`) before it (httpx builds an SSL context when a client is made
    and sets itself up on its first request: tens of ms each), so watching costs the
    client's event loop little while requests are being sent."""

    def __init__(self, targets: list[Target], interval_s: float = 1.0) -> None:
        import httpx

        self.targets = targets
        self.interval_s = interval_s
        self._texts: dict[str, list[str]] = defaultdict(list)
        self._first: dict[str, int] = {}  # target -> index of its first text, once scraped
        self._proc: dict[str, list[tuple[float, float, int]]] = defaultdict(list)
        self._task: asyncio.Task | None = None
        self._client = httpx.AsyncClient()
        self.host: list[hoststat.HostSample] = []  # the machine's CPU, on the client's clock

    async def _scrape(self, target: Target) -> str | None:
        if target.url is None:
            return None
        try:
            response = await self._client.get(target.url + "/metrics", timeout=2.0)
        except Exception:  # noqa: BLE001 - a failed scrape is a gap, not a failed run
            return None
        return response.text if response.status_code == 200 else None

    async def _round(self) -> None:
        host = hoststat.read(clock())  # before the scrapes' waits
        if host is not None:
            self.host.append(host)
        texts = await asyncio.gather(*(self._scrape(t) for t in self.targets))
        now = time.monotonic()
        for target, text in zip(self.targets, texts, strict=True):
            if target.pid is not None:
                got = procstat.sample(target.pid, children=target.children)
                if got is not None:
                    self._proc[target.name].append((now, got.cpu_s, got.rss_bytes))
            if text is not None:
                self._texts[target.name].append(text)
                self._first.setdefault(target.name, len(self._texts[target.name]) - 1)
                if target.pid is None:
                    self._proc_from_metrics(target.name, text, now)

    def _proc_from_metrics(self, name: str, text: str, now: float) -> None:
        cpu = rss = None
        for line in text.splitlines():
            if line.startswith(CPU_METRIC + " "):
                cpu = float(line.split()[1])
            elif line.startswith(RSS_METRIC + " "):
                rss = int(float(line.split()[1]))
        if cpu is not None and rss is not None:
            self._proc[name].append((now, cpu, rss))

    async def warm_up(self) -> None:
        """Scrape every target once, keeping nothing, before the load starts: the HTTP
        client's first use (~30 ms of httpx's set-up, in the loop that sends the requests)
        then does not stall every stream's sends when the measured requests begin."""
        await asyncio.gather(*(self._scrape(t) for t in self.targets))

    async def start(self) -> None:
        await self._round()
        self._task = asyncio.create_task(self._loop())

    async def _loop(self) -> None:
        while True:
            await asyncio.sleep(self.interval_s)
            await self._round()

    async def stop(self) -> dict[str, dict]:
        """Stop sampling, scrape once more; per target: counters, histograms, gauges and
        its process."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await self._round()
        await self._client.aclose()
        out = {}
        for target in self.targets:
            texts = self._texts.get(target.name, [])
            proc = self._proc.get(target.name, [])
            entry: dict = {"url": target.url, "scraped": len(texts) >= 2}
            if len(texts) >= 2:
                try:
                    scrapes = [parse(text) for text in texts]
                except ValueError:
                    entry["scraped"] = False
                else:
                    entry["counters"] = counter_deltas(scrapes[0], scrapes[-1])
                    entry["histograms"] = histogram_deltas(scrapes[0], scrapes[-1])
                    entry["gauges"] = gauge_stats(scrapes)
            source = None if not proc else "proc" if target.pid is not None else "metrics"
            entry["process"] = process_summary(
                proc[0] if proc else None, proc[-1] if len(proc) > 1 else None,
                max((p[2] for p in proc), default=None), source)
            out[target.name] = entry
        return out
