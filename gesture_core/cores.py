"""CPU cores shared with other work: generation must never run far below one thread's speed when Blender, a second
job or anything else is busy on the same cores.

torch's OpenMP threads spin at every barrier by default; when another process holds a core, the spinning threads
and the one they wait for take turns, and a job runs several times slower than on one thread. Asked to sleep at
its barriers (OMP_WAIT_POLICY=PASSIVE), OpenMP keeps the default thread count's speed on a quiet machine and one
thread's speed on a busy one (docs/design.md has the measurements). This module must not import torch.
"""

from __future__ import annotations

import os
import sys


def share_cpu_cores() -> bool:
    """Set OMP_WAIT_POLICY=PASSIVE unless the user chose a policy; call it before torch is imported (OpenMP reads it
    once, when torch loads). Returns whether it can still take effect in this process."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return "torch" not in sys.modules
