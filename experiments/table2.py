"""Table 2 of the paper (ablations): RECON vs Vanilla Sampling (no bottleneck, Gaussian fitted
to the encoder's outputs as the joint prior) vs Reactive (no graph) vs Random Actions (ECR),
through the same harness, worlds and scoring as Table 1.

    python experiments/table2.py --checkpoint CKPT --vanilla-checkpoint VCKPT --out runs/table2
    python experiments/table2.py --checkpoint /tmp/tiny --out /tmp/t2 --methods recon,reactive \
        --goal-distances 10 --goals 2 --worlds 2 --max-minutes 0.5 --nav-max-minutes 0.25

"Vanilla Sampling" needs a model trained WITHOUT the bottleneck (ModelConfig(bottleneck=False),
`recon train` with that model config): --vanilla-checkpoint. Without it the method is skipped
with a message (and noted in table2.md). Defaults as table1.py (held-out split, goals at 10,
20, 40, 80 m, 25 per distance, 25 worlds per chunk, 30 + 5 simulated minutes, H = 5 s).

Produces OUT/chunks/*.json (resumable), OUT/results.json, OUT/table2.md (ours beside the
paper's Table 2) and OUT/table2_per_env.png.

Runtime: GPU: its methods are Table 1's, so experiments/gpu_table1.sh builds it from copies
of their chunks (one H100, 100 worlds per method: recon 246 s, reactive 170 s, ecr 219 s,
vanilla_sampling 199 s; docs/gpu_runs/table1_s15/table2/, docs/RESULTS.md section 3c).
CPU (2 cores shared with other jobs, load ~9; the small command above, untrained 64x48
width-0.25 checkpoint): 101 s wall (recon 55 s, reactive 30 s).
"""

from __future__ import annotations

import argparse

from common import entry
from tables import add_table_args, run_table

# The paper's Table 2 (exploration s, navigation s, SCT): its RECON / Random Actions rows
# differ slightly from Table 1's (09:56 / 00:25.8 vs 09:54 / 00:26).
PAPER = {
    "reactive": (714.0, 37.4, 0.63),
    "ecr": (894.0, 31.4, 0.73),
    "vanilla_sampling": (846.0, 28.7, 0.83),
    "recon": (596.0, 25.8, 0.92),
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_table_args(p, methods_default=",".join(PAPER))
    args = p.parse_args(argv)
    return run_table(args, name="table2", title="Table 2: ablations", paper=PAPER)


if __name__ == "__main__":
    entry(main)
