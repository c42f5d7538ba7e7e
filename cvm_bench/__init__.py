"""cvm-bench: ManiSkill 3 benchmark suite for embodied exploration (CVM and baselines).

``import cvm_bench`` registers every task id with gymnasium, lazily: SAPIEN and ManiSkill are
imported by the first ``gym.make`` of a CVM task (see ``cvm_bench.tasks``), so importing the
package, ``cvm_bench.coverage`` or the CLI stays light.
"""

import os as _os

# Nothing may be downloaded at run time: make ManiSkill fail instead of prompting.
_os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")

__version__ = "0.1.0"

from cvm_bench import tasks as _tasks  # noqa: E402,F401  (registers the task ids, lazily)
