r"""Checks that a sweep report is complete (CI runs it after the :smoke sweep).

  python -m experiments.check_report --report=WORKDIR/report \
      --csv=occlusion_sweep.csv,best_groups.csv,train_performance.csv
"""

from __future__ import annotations

from absl import app, flags, logging

from experiments.analysis import report

_REPORT = flags.DEFINE_string("report", None, "the report folder (WORKDIR/report)")
_CSV = flags.DEFINE_list("csv", [], "CSV files that must exist and hold rows")
flags.mark_flags_as_required(["report"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    counts = report.verify_report(_REPORT.value, _CSV.value)
    logging.info("report %s is complete: %s", _REPORT.value, counts)


if __name__ == "__main__":
    app.run(main)
