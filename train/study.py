"""Simulated user study of paper 1 (Sec. V): personalised online-learning CTC (LoG-GP feedforward)
versus fixed PD gains (low, high, tuned on a surrogate) and RL baselines (PPO, SAC).

The command line of :mod:`rehyb_envs.study` (``python train/study.py --help``); see docs/study.md.
"""

from rehyb_envs.study.cli import main

if __name__ == "__main__":
    main()
