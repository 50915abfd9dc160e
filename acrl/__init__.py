"""Action-constrained RL benchmark tasks (Kasaura et al. 2023) on ``bilevel``.

HalfCheetah + power constraint (``hc_o``), Hopper + M (``h_m``) and Reacher + L2 (``r_l2``)
on gymnasium's v5 MuJoCo environments; ``examples/acrl.py`` trains them (Hydra, the
configuration is ``configs/acrl``, the package ``acrl.conf``). Nothing here is DQCT's, and
``bilevel`` knows nothing of it.
"""

from .tasks import TASKS, Task, make_task

__all__ = ["TASKS", "Task", "make_task"]
