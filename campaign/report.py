"""``DIR/report.md`` and its PNGs from ``DIR/runs.csv`` (works on a partial campaign too).

* convergence rate per variant and grid cell with a 95 % Wilson score interval
  (``convergence.png``), and a paired table when there are several variants (the variants run
  on identical samples, so "only A converged" vs "only B converged" is a fair comparison);
* distributions of the time to 1 px (converged runs) and of the final image error
  (``time_to_1px.png``, ``final_error.png``);
* convergence rate vs each sampled field, binned, per variant side by side
  (``convergence_vs_<field>.png``): where the method breaks;
* how runs ended (reasons), failed runs with their error.
"""
from __future__ import annotations

import math
import re
from collections import Counter
from pathlib import Path

import numpy as np

from .spec import CampaignSpec
from .store import is_number, read_runs

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k / n (``(nan, nan)`` when n = 0)."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / den
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))   # lo <= p <= hi exactly


def _pct(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100.0 * x:.1f} %"


def _num(x, fmt="{:.3g}") -> str:
    return "-" if x is None or not (isinstance(x, (int, float)) and math.isfinite(x)) else fmt.format(x)


def _quantiles(vals: list[float]) -> tuple[float, float, float]:
    if not vals:
        return math.nan, math.nan, math.nan
    q = np.quantile(np.asarray(vals, float), [0.1, 0.5, 0.9])
    return float(q[0]), float(q[1]), float(q[2])


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")


def _cell_label(spec: CampaignSpec, cell: int) -> str:
    c = spec.cells[cell]
    return ", ".join(f"{k} = {v}" for k, v in c.items()) if c else "all runs"


def _stats(rs: list[dict]) -> dict:
    ok = [r for r in rs if r["status"] == "ok"]
    k = sum(bool(r["converged"]) for r in ok)
    lo, hi = wilson(k, len(ok))
    ttp = [r["time_to_1px_s"] for r in ok if r["converged"] and is_number(r["time_to_1px_s"])]
    fe = [r["final_image_error_px"] for r in ok if is_number(r["final_image_error_px"])]
    return {"runs": len(rs), "ok": len(ok), "failed": len(rs) - len(ok),
            "diverged": sum(bool(r["diverged"]) for r in ok), "converged": k,
            "rate": k / len(ok) if ok else math.nan, "lo": lo, "hi": hi,
            "ttp": ttp, "final": fe}


def _bins(values: list, max_bins: int = 8):
    """Bin a sampled field's values: list of (label, x position or None, predicate)."""
    nums = [v for v in values if is_number(v)]
    uniq = sorted(set(values), key=lambda v: (not is_number(v), v if is_number(v) else str(v)))
    if len(nums) != len(values) or len(uniq) <= max_bins:
        return [(f"{u:.4g}" if is_number(u) else str(u), u if is_number(u) else None, (lambda v, u=u: v == u))
                for u in uniq]
    edges = np.unique(np.quantile(np.asarray(nums, float), np.linspace(0, 1, max_bins + 1)))
    out = []
    for i in range(len(edges) - 1):
        a, b = float(edges[i]), float(edges[i + 1])
        last = i == len(edges) - 2
        pred = (lambda v, a=a, b=b, last=last: a <= v <= b if last else a <= v < b)
        out.append((f"[{a:.4g}, {b:.4g}{']' if last else ')'}", None, pred))
    return out


def _figures(out: Path, spec: CampaignSpec, recs: list[dict], variants: list[str], cells: list[int]) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    colors = {v: f"C{i}" for i, v in enumerate(variants)}
    ncell = len(cells)

    # convergence rate with Wilson CI, grouped by cell, one bar per variant
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * ncell * len(variants)), 3.8))
    width = 0.8 / len(variants)
    for j, v in enumerate(variants):
        xs, ys, err = [], [], [[], []]
        for i, c in enumerate(cells):
            s = _stats([r for r in recs if r["variant"] == v and r["cell"] == c])
            if not s["ok"]:
                continue
            xs.append(i + (j - (len(variants) - 1) / 2) * width)
            ys.append(100 * s["rate"])
            err[0].append(100 * (s["rate"] - s["lo"]))
            err[1].append(100 * (s["hi"] - s["rate"]))
        if xs:
            ax.bar(xs, ys, width=width * 0.95, color=colors[v], label=v, yerr=err, capsize=4)
    ax.set_xticks(range(ncell), [_cell_label(spec, c) for c in cells], fontsize=8)
    ax.set_ylabel("converged [%] (95 % Wilson CI)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{spec.name}: convergence (final |y - y_d| < {spec.converged_px:g} px)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "convergence.png", dpi=110)
    plt.close(fig)
    made.append("convergence.png")

    # distributions: time to 1 px (histogram), final error (ECDF)
    for fname, key, xlabel in (("time_to_1px.png", "ttp", "time to 1 px [s] (converged runs)"),
                               ("final_error.png", "final", "final image error [px]")):
        fig, axes = plt.subplots(1, ncell, figsize=(4.2 * ncell, 3.4), squeeze=False)
        for ax, c in zip(axes[0], cells):
            any_data = False
            allv = [x for v in variants for x in _stats([r for r in recs if r["variant"] == v and r["cell"] == c])[key]]
            for v in variants:
                st = _stats([r for r in recs if r["variant"] == v and r["cell"] == c])
                vals = st[key]
                if not vals:
                    if st["ok"]:
                        ax.plot([], [], color=colors[v], label=f"{v} (none of {st['ok']} runs)")
                    continue
                any_data = True
                if key == "ttp":
                    lo, hi = min(allv), max(allv)
                    bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 21)
                    ax.hist(vals, bins=bins, histtype="step", lw=1.6, color=colors[v], label=f"{v} (n={len(vals)})")
                else:   # ECDF over all runs that did not fail; runs without a final error count as never
                    x = np.sort(np.maximum(np.asarray(vals, float), 1e-6))
                    y = np.arange(1, len(x) + 1) / st["ok"]
                    ax.step(np.concatenate([[x[0]], x, [x[-1] * 3]]), np.concatenate([[0.0], y, [y[-1]]]),
                            where="post", color=colors[v],
                            label=f"{v} (n={st['ok']}, {st['ok'] - len(x)} without final error)")
            if key == "final":
                ax.set_xscale("log")
                ax.axvline(spec.converged_px, color="k", ls=":", lw=1)
                ax.set_ylabel("fraction of runs with final error <= x")
                ax.set_ylim(0, 1.02)
            else:
                ax.set_ylabel("runs")
            if not any_data:
                ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
            else:
                ax.legend(fontsize=7)
            ax.set_xlabel(xlabel)
            ax.set_title(_cell_label(spec, c), fontsize=8)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        made.append(fname)

    # convergence vs each reported sampled field
    for d in spec.params:
        if not d.reported or d.is_grid:
            continue
        fig, axes = plt.subplots(1, ncell, figsize=(4.2 * ncell, 3.4), squeeze=False)
        bins = _bins([r.get(d.field) for r in recs if r["status"] == "ok"])
        for ax, c in zip(axes[0], cells):
            for j, v in enumerate(variants):
                rs = [r for r in recs if r["variant"] == v and r["cell"] == c and r["status"] == "ok"]
                xs, ys, lo, hi = [], [], [], []
                for b, (label, xpos, pred) in enumerate(bins):
                    sel = [r for r in rs if r.get(d.field) is not None and pred(r[d.field])]
                    if not sel:
                        continue
                    k = sum(bool(r["converged"]) for r in sel)
                    a, bb = wilson(k, len(sel))
                    xs.append(b + (j - (len(variants) - 1) / 2) * 0.08)
                    ys.append(100 * k / len(sel))
                    lo.append(100 * (k / len(sel) - a))
                    hi.append(100 * (bb - k / len(sel)))
                if xs:
                    ax.errorbar(xs, ys, yerr=[lo, hi], fmt="o-", color=colors[v], capsize=3, label=v, ms=4)
            ax.set_xticks(range(len(bins)), [b[0] for b in bins], rotation=35, ha="right", fontsize=7)
            ax.set_ylim(-5, 105)
            ax.set_ylabel("converged [%]")
            ax.set_xlabel(d.field)
            ax.set_title(_cell_label(spec, c), fontsize=8)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        fig.tight_layout()
        name = f"convergence_vs_{_safe(d.field)}.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        made.append(name)
    return made


def write_report(out_dir: str | Path, spec: CampaignSpec, figures: bool = True) -> Path:
    """Write ``out_dir/report.md`` (+ PNGs) from ``out_dir/runs.csv``; returns the report path."""
    out = Path(out_dir)
    _, recs, dups = read_runs(out / "runs.csv")
    order = {v.name: i for i, v in enumerate(spec.variants)}
    variants = [v.name for v in spec.variants if any(r["variant"] == v.name for r in recs)]
    cells = sorted({r["cell"] for r in recs})
    L = [f"# Campaign `{spec.name}`", ""]
    if spec.description:
        L += [spec.description, ""]
    L += [f"- campaign file: `{spec.source}`; base scenario: `{spec.scenario}`",
          f"- seed {spec.seed}; {spec.runs} run(s) per variant and grid cell; {len(spec.cells)} grid cell(s); "
          f"{len(spec.variants)} variant(s); **{len(recs)} of {spec.total_runs} runs recorded**"
          + ("" if len(recs) >= spec.total_runs else " (partial: `--resume` completes it)"),
          f"- converged = the run completed without divergence and its final image error is below "
          f"{spec.converged_px:g} px; rates are over runs that did not fail (raise), with 95 % Wilson intervals",
          f"- transport: {spec.transport}"]
    if dups:
        L.append(f"- WARNING: {dups} duplicate run_id row(s) in runs.csv ignored")
    if spec.base:
        L += ["", "Fixed overrides: " + ", ".join(f"`{k} = {v}`" for k, v in spec.base.items())]
    L += ["", "| variant | overrides |", "|---|---|"]
    L += [f"| {v.name} | {', '.join(f'`{k} = {x}`' for k, x in v.overrides.items()) or '-'} |" for v in spec.variants]
    if spec.params:
        L += ["", "| sampled field | distribution |", "|---|---|"]
        L += [f"| `{d.field}` | {d.kind} {', '.join(f'{k}={v}' for k, v in d.args.items())} |" for d in spec.params]
    if not recs:
        L += ["", "No run recorded yet."]
        path = out / "report.md"
        path.write_text("\n".join(L) + "\n")
        return path

    L += ["", "## Convergence", "",
          "| variant | grid cell | runs | failed | diverged | converged | rate | 95 % CI | time to 1 px p10 / p50 / p90 [s] | final error p50 [px] |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for c in cells:
        for v in variants:
            s = _stats([r for r in recs if r["variant"] == v and r["cell"] == c])
            if not s["runs"]:
                continue
            q = _quantiles(s["ttp"])
            L.append(f"| {v} | {_cell_label(spec, c)} | {s['runs']} | {s['failed']} | {s['diverged']} | "
                     f"{s['converged']} | {_pct(s['rate'])} | {_pct(s['lo'])} - {_pct(s['hi'])} | "
                     f"{' / '.join(_num(x) for x in q)} | {_num(_quantiles(s['final'])[1])} |")
    if len(cells) > 1:
        for v in variants:
            s = _stats([r for r in recs if r["variant"] == v])
            L.append(f"| **{v}** | all cells | {s['runs']} | {s['failed']} | {s['diverged']} | {s['converged']} | "
                     f"{_pct(s['rate'])} | {_pct(s['lo'])} - {_pct(s['hi'])} | "
                     f"{' / '.join(_num(x) for x in _quantiles(s['ttp']))} | {_num(_quantiles(s['final'])[1])} |")

    if len(variants) > 1:
        a = variants[0]
        L += ["", f"### Paired: `{a}` vs the others on identical samples", "",
              "| grid cell | other | pairs | both converged | only " + a + " | only other | neither |",
              "|---|---|---|---|---|---|---|"]
        for c in cells:
            base = {r["index"]: r for r in recs if r["variant"] == a and r["cell"] == c and r["status"] == "ok"}
            for b in variants[1:]:
                other = {r["index"]: r for r in recs if r["variant"] == b and r["cell"] == c and r["status"] == "ok"}
                common = sorted(set(base) & set(other))
                cnt = Counter((bool(base[i]["converged"]), bool(other[i]["converged"])) for i in common)
                L.append(f"| {_cell_label(spec, c)} | {b} | {len(common)} | {cnt[(True, True)]} | "
                         f"{cnt[(True, False)]} | {cnt[(False, True)]} | {cnt[(False, False)]} |")

    made = _figures(out, spec, recs, sorted(variants, key=order.get), cells) if figures else []
    if "convergence.png" in made:
        L += ["", "![convergence](convergence.png)"]
    L += ["", "## Time to 1 px and final image error", ""]
    if "time_to_1px.png" in made:
        L += ["![time to 1 px](time_to_1px.png)", "", "![final error](final_error.png)", ""]

    vs = [d for d in spec.params if d.reported and not d.is_grid]
    if vs:
        L += ["## Convergence vs sampled fields", "",
              "Binned by quantiles of the sampled values (or per value for few distinct values); "
              "rate per bin with its Wilson 95 % interval. Tables pool the grid cells; the figures split them.", ""]
        for d in vs:
            bins = _bins([r.get(d.field) for r in recs if r["status"] == "ok"])
            L += [f"### `{d.field}`", "", "| bin | " + " | ".join(variants) + " |",
                  "|---|" + "---|" * len(variants)]
            for label, _, pred in bins:
                row = []
                for v in variants:
                    sel = [r for r in recs if r["variant"] == v and r["status"] == "ok"
                           and r.get(d.field) is not None and pred(r[d.field])]
                    k = sum(bool(r["converged"]) for r in sel)
                    row.append(f"{k}/{len(sel)} ({_pct(k / len(sel)) if sel else '-'})")
                L.append(f"| {label} | " + " | ".join(row) + " |")
            name = f"convergence_vs_{_safe(d.field)}.png"
            if name in made:
                L += ["", f"![convergence vs {d.field}]({name})"]
            L.append("")

    L += ["## How runs ended", "", "| variant | status | reason | runs |", "|---|---|---|---|"]
    cnt = Counter((r["variant"], r["status"], (r["reason"] or "")[:140]) for r in recs)
    for (v, st, why), n in sorted(cnt.items(), key=lambda kv: (order.get(kv[0][0], 99), kv[0][1], -kv[1])):
        L.append(f"| {v} | {st} | {why.replace('|', '/')} | {n} |")
    failed = [r for r in recs if r["status"] == "failed"]
    if failed:
        L += ["", f"Failed runs ({len(failed)}; first 20):", ""]
        for r in failed[:20]:
            L.append(f"- `{r['run_id']}`: {(r['error'] or r['reason'] or '')[:300]}")
    walls = [r["task_wall_s"] for r in recs if is_number(r.get("task_wall_s"))]
    if walls:
        L += ["", f"Task wall time per run: mean {np.mean(walls):.2f} s, max {np.max(walls):.2f} s "
                  f"(sum {np.sum(walls):.0f} s of worker time)."]
    L += ["", "Any run is reproducible from (seed, index): `campaign.load_campaign(FILE).task(VARIANT, INDEX)` "
              "gives its scenario document; `helivs campaign FILE --out DIR --only VARIANT/INDEX` reruns it."]
    path = out / "report.md"
    path.write_text("\n".join(L) + "\n")
    return path
