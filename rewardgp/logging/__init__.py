"""TensorBoard and run-directory helpers shared by every trainer.

A run directory holds TensorBoard events, ``summary.json``, checkpoints and whatever the
method writes (``world.json``, ``reward.npy``, ...). Files are written atomically (a
temporary file, then ``os.replace``), so a run stopped at any moment leaves either the old
or the new file, never half of one, and a failed write leaves no temporary file.
Checkpoints hold only tensors and plain values and load without running code
(``torch.load(weights_only=True)``).
"""

from rewardgp.logging.run import (
    CheckpointError,
    RunLogger,
    atomic_save,
    check_plain,
    load_checkpoint,
    safe_load,
    write_json,
)

__all__ = ["CheckpointError", "RunLogger", "atomic_save", "check_plain", "load_checkpoint", "safe_load", "write_json"]
