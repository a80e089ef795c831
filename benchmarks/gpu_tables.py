"""The GPU run's tables (issue 31), printed from its results files only, so that a figure in the docs cannot
drift from its run:

    python -m benchmarks.gpu_tables [PREFIX]      # default benchmarks/results/gpu_h200

reads ``PREFIX_fused_cuda.json`` (``python -m benchmarks --only fused``: the fused CUDA kernel against the
``jax.vmap`` loop), ``PREFIX_mjx.json`` (MJX at the same batches) and ``PREFIX_grad.json`` (the batched
gradient through XLA), all written by ``benchmarks/gpu_run.sh``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

DEFAULT = Path(__file__).parent / "results" / "gpu_h200"


def tables(prefix: Path) -> list[str]:
    fused = json.loads(Path(f"{prefix}_fused_cuda.json").read_text())
    mjx = json.loads(Path(f"{prefix}_mjx.json").read_text())
    grad = json.loads(Path(f"{prefix}_grad.json").read_text())
    m = fused["machine"]
    f = fused["fused"]
    lines = [f"{m['device']}, jax {m['jax']}, {m['cores']}-core {m['cpu']} host; NDOB-FCSCC on the Puma 560, "
             f"{f['steps']} steps at 1 kHz, backend `{f['backend']}`, {f['block']} threads a block.", "",
             "| dtype | batch | fused CUDA kernel (steps/s) | jax.vmap loop (steps/s) | kernel / vmap | "
             "max peak diff vs vmap (N) | runs ending NONFINITE | compile (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for dtype, d in f["dtypes"].items():
        for e in d["batched"]:
            if "error" in e:
                lines.append(f"| {dtype} | {e['batch']} | {e['error'][:60]} | | | | | |")
                continue
            fmt = lambda key, spec: "-" if e.get(key) is None else format(e[key], spec)  # noqa: E731
            lines.append(f"| {dtype} | {e['batch']} | {e['steps_per_s']:.3g} | {fmt('vmap_steps_per_s', '.3g')} | "
                         f"{fmt('over_vmap', '.1f')} | {fmt('max_peak_diff_vs_vmap_N', '.2e')} | "
                         f"{e['divergent_runs']} | {e['compile_s']:.1f} |")
    for c in f.get("f32_vs_f64", []):
        lines.append("")
        lines.append(f"float32 against float64, batch {c['batch']}: peak force max |diff| {c['max_peak_diff_N']:.3g} N "
                     f"over {c['runs_compared']} runs ({c['divergent_f32']} float32 and {c['divergent_f64']} float64 "
                     "runs ending NONFINITE, not compared).")
    mb = mjx.get("baseline_mjx", {}).get("batched", [])
    if mb:
        lines += ["", "MJX plant with the same JAX controller (float64, "
                  f"{mjx['baseline_mjx'].get('steps', '?')} steps): "
                  + "; ".join(f"batch {e['batch']}: {e['steps_per_s']:.3g} steps/s" for e in mb if "steps_per_s" in e)
                  + "."]
    for dtype, g in grad.get("grad_gpu", {}).items():
        lines += ["", f"Batched gradient of the tuning loss through XLA ({dtype}, batch {g['batch']}, {g['steps']} "
                  f"steps): forward {g['forward_s']:.3f} s; value_and_grad {g['plain']['value_and_grad_s']:.2f} s "
                  f"({g['plain']['ratio']:.1f}x the forward), with jax.checkpoint "
                  f"{g['checkpoint']['value_and_grad_s']:.2f} s ({g['checkpoint']['ratio']:.1f}x); first calls "
                  f"{g['plain']['first_s']:.0f} s and {g['checkpoint']['first_s']:.0f} s with compiling; "
                  f"plain against checkpoint {g['max_abs_diff_plain_vs_checkpoint']:.1e}."]
    return lines


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    print("\n".join(tables(Path(argv[0]) if argv else DEFAULT)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
