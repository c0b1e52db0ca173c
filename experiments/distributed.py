"""Multi-host runs: `jax.distributed.initialize()` from command-line flags.

A binary that imports this module gets `--distributed` (and, for hand-launched processes,
`--coordinator_address`, `--num_processes`, `--process_id`); its main calls `initialize()`
before anything touches a device. On a cluster JAX reads those values from the environment
(SLURM, Open MPI, Kubernetes, Cloud TPU), so `--distributed` alone is enough there. CPU
processes exchange collectives over gloo, so the multi-host path also runs (and is tested) on
one machine with several local processes.
"""

from __future__ import annotations

import jax
from absl import flags, logging

_DISTRIBUTED = flags.DEFINE_bool(
    "distributed", False, "call jax.distributed.initialize(): one process of a multi-host run"
)
_COORDINATOR = flags.DEFINE_string(
    "coordinator_address", None, "host:port of process 0 (default: from the cluster environment)"
)
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "processes in the run")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "this process's index, 0 first")


def initialize() -> None:
    """Joins the multi-host run when --distributed is set; does nothing otherwise."""
    if not _DISTRIBUTED.value:
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=_COORDINATOR.value,
        num_processes=_NUM_PROCESSES.value,
        process_id=_PROCESS_ID.value,
    )
    logging.info("process %d of %d, %d local / %d global devices", jax.process_index(),
                 jax.process_count(), jax.local_device_count(), jax.device_count())  # fmt: skip
