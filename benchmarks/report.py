"""Summarise a pytest-benchmark JSON (default benchmarks/latest.json): medians, ratios to kornia, memory.

python benchmarks/report.py [path.json]
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path


def main(path: str = "benchmarks/latest.json") -> None:
    data = json.loads(Path(path).read_text())
    print(f"machine: {data['machine_info'].get('cpu', {}).get('brand_raw', '?')}, torch threads as run")
    groups: dict[str, dict[str, dict]] = defaultdict(dict)
    for bench in data["benchmarks"]:
        method = bench["params"].get("method", bench["name"]) if bench.get("params") else bench["name"]
        groups[bench["group"] or bench["name"]][str(method)] = bench
    print("| group | method | median ms | / kornia | peak MiB |\n|---|---|---|---|---|")
    for group in sorted(groups):
        entries = groups[group]
        base = entries.get("kornia_tps")
        for method, bench in sorted(entries.items()):
            median = bench["stats"]["median"] * 1000
            ratio = f"{median / (base['stats']['median'] * 1000):.3f}" if base else ""
            peak = bench.get("extra_info", {}).get("peak_mib")
            print(f"| {group} | {method} | {median:.2f} | {ratio} | {'' if peak is None else f'{peak:.0f}'} |")


if __name__ == "__main__":
    main(*sys.argv[1:])
