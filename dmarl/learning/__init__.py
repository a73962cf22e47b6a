"""dmarl.learning: the shared policy, REINFORCE, pretraining, training and evaluation.

- ``network``: the policy network (fully connected, softmax over the 4 actions);
- ``checkpoint``: safetensors checkpoints with their training config;
- ``policies``: what a mission flies (random, sweep, greedy, a network) and ``load_policy``;
- ``reinforce``: returns, baselines, importance weights, the loss and one update (pure);
- ``gridworld`` / ``pretrain``: the vectorised grid world and the paper's first stage;
- ``simtrain``: training in the simulator; ``offline``: learning from recordings;
- ``evaluate``: seeded evaluation with 95% intervals; ``curves``, ``plots``, ``artifacts``:
  learning curves, their pictures and the files a run leaves.

Importing the package imports nothing heavy; torch and matplotlib load with the modules
that need them. See docs/learning.md.
"""
