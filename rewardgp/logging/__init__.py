"""TensorBoard and run-directory helpers shared by every trainer.

A run directory holds TensorBoard events, ``summary.json``, checkpoints and whatever the
method writes (``world.json``, ``reward.npy``, ...). Files are written atomically (a
temporary file, then ``os.replace``), so a run stopped at any moment leaves either the old
or the new file, never half of one.
"""

from rewardgp.logging.run import RunLogger, atomic_save, load_checkpoint, write_json

__all__ = ["RunLogger", "atomic_save", "load_checkpoint", "write_json"]
