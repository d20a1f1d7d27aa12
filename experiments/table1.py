"""Table 1 of the paper: every method explores held-out worlds to a goal image, then navigates
to it again; exploration time, navigation time, SCT and success with 95% bootstrap CIs.

    python experiments/table1.py --checkpoint CKPT --out runs/table1            # GPU defaults
    python experiments/table1.py --checkpoint CKPT --out runs/table1 --vanilla-checkpoint V
    python experiments/table1.py --checkpoint /tmp/tiny --out /tmp/t1 --goal-distances 10 \
        --goals 2 --worlds 2 --max-minutes 0.5 --nav-max-minutes 0.25                 # CPU

(/tmp/tiny: an untrained LatentGoalModel(ModelConfig(image_width=64, image_height=48,
width=0.25)) written by recon_jax.checkpoint.save_model_only, as tests/test_experiments.py does.)

Defaults: all of baselines.METHODS (vanilla_sampling is skipped, with a message, unless
--vanilla-checkpoint gives a bottleneck=False model), held-out split (families cycled, incl. the
two never seen in training), goal distances 10, 20, 40, 80 m (the map grows to 110 m to fit 80
m), 25 goals per distance = 100 goals per method, 25 worlds per chunk, 30 simulated minutes of
exploration (the paper's slowest baseline averages 23:36) and 5 of navigation, H = 5 s.

Produces OUT/chunks/<method>_d<m>_c<k>.json (one per finished chunk; a rerun skips them),
OUT/results.json (settings, per-method and per-distance summaries with CIs, every episode row),
OUT/table1.md (ours beside the paper's numbers, mm:ss) and OUT/table1_per_env.png (exploration
and navigation time per scene family, failures hatched, like the paper's appendix figure).

Runtime: GPU (one H100, sessions 15 and 21): 100 worlds in one chunk per method
(--mix-distances --goals 25 --worlds 100 --no-finetune, via experiments/gpu_table1.sh): recon
246 s, reactive 170 s, ecr 219 s, vanilla_sampling 199 s, ving 175 s, infobot 161 s, ppo_rnd
162 s, ans 232 s, env build and compilation included (docs/RESULTS.md section 3c).
CPU (2 cores shared with other jobs, load ~9; the small command above, untrained 64x48
width-0.25 checkpoint, 7 methods, vanilla skipped): 278 s wall, of
which 24-55 s per method (mostly compilation: each method's cycle compiles once per env).
CPU, 2 cores, the shipped model, 6 m goals, 2 + 1 minutes, 16 worlds per chunk: 113-154 s per
method and chunk (docs/RESULTS.md section 3, session 12: 4 methods x 112 goals in 66 min;
session 13: the other 4, vanilla_sampling, infobot, ppo_rnd and ans, 154-293 s per method and
chunk, 5,600 s).
"""

from __future__ import annotations

import argparse

from common import entry
from tables import add_table_args, run_table

from recon_jax.baselines import METHODS

PAPER = {name: m.paper for name, m in METHODS.items() if m.paper is not None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_table_args(p, methods_default=",".join(METHODS))
    args = p.parse_args(argv)
    return run_table(args, name="table1", title="Table 1: exploration and goal reaching",
                     paper=PAPER)  # fmt: skip


if __name__ == "__main__":
    entry(main)
