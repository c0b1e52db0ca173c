"""FreshNet quality targets, training throughput and time to reach the targets.

    python -m benchmarks.freshnet --dataset=PATH [--variant=default] [--max-steps=N] \
        [--batch-size=B] [--workdir=DIR] [--stop-at-step=S] [--set key=value ...]

Trains configs/train_freshnet.py (training occlusion limit 95%, testing 85%, as the paper) on a
dataset folder and prints, for the test split (each member's best checkpoint by validation
neutral F1), the issue's targets:

  neutral F1 >= 0.95; centre error <= 5 mm; mean angle error >= 40% below the best
  constant-axis baseline (the better of the zero axis and the mean training axis); median
  angle error <= 15 deg on the fruits whose calyx pixel is visible;

and the axis line error (the angle between predicted and true axes with the calyx's side
ignored, what the symmetric axis loss `loss.axis_loss='abs_cos'` can learn), the recall by
truncation (the fraction of the fruit outside the image, `Labels.truncation`), then the
training throughput (samples per second, data loading included, compile and evaluations
excluded) and, from the validation curve in WORKDIR/metrics.jsonl, the first
step and wall time at which each target (and all of them) held. Without --dataset it says how
to build the default synthetic orchard's dataset. --stop-at-step=S ends the run at step S,
checkpointed in --workdir (the schedule still spans --max-steps): the same command with a
higher S, or without it, goes on from there, so that a long run can be taken in chunks.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import jax
from absl import logging

from benchmarks import add_set_argument, freshnet_config, save_settings
from freshnet_jax.train import train_and_evaluate

BUILD_HINT = """no --dataset given. Build the default synthetic orchard's datasets first:

    python -m experiments.make_orchard --config=configs/orchard.py --workdir=ORCHARD
    python -m experiments.train_splat --config=configs/train_splat.py --workdir=SPLAT \\
        --config.data=ORCHARD
    python -m experiments.build_dataset --config=configs/build_dataset.py --workdir=BUILD \\
        --config.orchard=ORCHARD --config.splat=SPLAT/splat.ply

then: python -m benchmarks.freshnet --dataset=BUILD/rendered (or BUILD/original)"""


def targets(m: dict, prefix: str = "") -> dict[str, tuple[float, str, bool]]:
    """{name: (value, target text, met)} for the metrics `m` (keys with `prefix`)."""
    g = lambda k: float(m.get(prefix + k, float("nan")))  # noqa: E731
    baseline = min(g("zero_axis_angle_error_deg"), g("constant_axis_angle_error_deg"))
    return {
        "neutral F1": (g("neutral_f1"), ">= 0.95", g("neutral_f1") >= 0.95),
        "centre error mm": (g("position_error_mm"), "<= 5", g("position_error_mm") <= 5.0),
        "angle error deg": (
            g("angle_error_deg"),
            f"<= {0.6 * baseline:.1f} (0.6 x {baseline:.1f} baseline)",
            g("angle_error_deg") <= 0.6 * baseline,
        ),  # fmt: skip
        "calyx-visible median deg": (
            g("angle_error_calyx_visible_median_deg"),
            "<= 15",
            g("angle_error_calyx_visible_median_deg") <= 15.0,
        ),  # fmt: skip
    }


def time_to_targets(metrics_file: str, prefix: str) -> dict[str, tuple[int, float] | None]:
    """First (step, wall seconds) of the validation rows at which each target held."""
    first: dict[str, tuple[int, float] | None] = {}
    with open(metrics_file) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    for row in rows:
        if prefix + "neutral_f1" not in row:
            continue
        t = targets(row, prefix)
        met = {name: ok for name, (_, _, ok) in t.items()}
        met["all"] = all(met.values())
        for name, ok in met.items():
            if ok and first.get(name) is None:
                first[name] = (row["step"], row["eval/wall_seconds"])
            first.setdefault(name, None)
    return first


def truncation_recall(per_truncation: dict) -> str:
    """'[0, 0.1) 0.99 (n=512), ...': `metrics.evaluate`'s per_truncation as one line."""
    e = per_truncation["edges"]
    cells = []
    pairs = zip(per_truncation["recall"], per_truncation["num_labels"], strict=True)
    for i, (r, n) in enumerate(pairs):
        close = "]" if i == len(e) - 2 else ")"
        cells.append(f"[{e[i]:g}, {e[i + 1]:g}{close} {float(r):.2f} (n={int(n)})")
    return ", ".join(cells)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="")
    parser.add_argument("--variant", default="default", choices=("default", "smoke", "paper"))
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--workdir", default=None, help="default: a temporary folder")
    parser.add_argument("--stop-at-step", type=int, default=None, help="needs --workdir")
    add_set_argument(parser)
    args = parser.parse_args()
    if not args.dataset:
        raise SystemExit(BUILD_HINT)
    if args.stop_at_step is not None and not args.workdir:
        parser.error("--stop-at-step needs --workdir (the run goes on from its checkpoints)")
    logging.set_verbosity(logging.WARNING)
    settings = dict(variant=args.variant, max_steps=args.max_steps, batch_size=args.batch_size,
                    set=list(args.set))  # fmt: skip
    config = freshnet_config(settings)
    config.dataset = args.dataset
    workdir = args.workdir or tempfile.mkdtemp(prefix="freshnet_bench_")
    save_settings(workdir, settings)  # benchmarks.freshnet_recall reads them back
    print(f"dataset {args.dataset}, variant {args.variant}, {config.max_steps} steps, batch "
          f"{config.data.batch_size}, devices {jax.devices()}, workdir {workdir}")  # fmt: skip
    start = time.perf_counter()
    result = train_and_evaluate(config, workdir, stop_at_step=args.stop_at_step)
    wall = time.perf_counter() - start
    if not result["members"]:
        print(f"stopped at step {result['steps']} of {config.max_steps} ({wall:.0f} s), "
              f"checkpointed in {workdir}: run again with a higher --stop-at-step, or without "
              "it, to go on")  # fmt: skip
        return
    multi = len(result["members"]) > 1
    for k, m in enumerate(result["members"]):
        print(
            f"\nmember {k}: train limit {m['train_occlusion_limit']}, seed {m['seed']}, "
            f"test limit {m['test_occlusion_limit']} (truncation {m['test_truncation_limit']}), "
            f"best step {m['best_step']} (test split)"
        )
        for name, (value, goal, ok) in targets(m).items():
            print(f"  {name:26s} {value:8.3f}  target {goal:34s} {'MET' if ok else 'missed'}")
        line = float(m.get("axis_line_error_deg", float("nan")))
        print(f"  {'axis line error deg':26s} {line:8.3f}  (the calyx's side ignored; no target)")
        print(f"  recall by truncation       {truncation_recall(m['per_truncation'])}")
        prefix = f"eval/member_{k}/" if multi else "eval/"
        reached = time_to_targets(os.path.join(workdir, "metrics.jsonl"), prefix)
        for name, hit in reached.items():
            when = "never (validation)" if hit is None else f"step {hit[0]}, {hit[1]:.0f} s"
            print(f"  reached on validation: {name:26s} {when}")
    sps = result["samples_per_second"]  # None when a resumed run had no step left to take
    rate = "n/a (no step taken in this run)" if sps is None else f"{sps:.1f} samples/s"
    print(f"\nthroughput {rate} (x{len(result['members'])} models; this call), "
          f"{result['steps']} steps, wall {wall:.0f} s (this call; the times to the targets "
          "above count from the run's start, resumes included)")  # fmt: skip


if __name__ == "__main__":
    main()
