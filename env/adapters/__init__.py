"""Stateful wrappers around the pure game for the ecosystems that expect one: the
playground-style `PommermanEnv` (dict observations, stepped by the compiled kernel), a
Gymnasium environment (`gym`, the ``[gym]`` extra) and a PettingZoo ParallelEnv
(`pettingzoo`, the ``[pettingzoo]`` extra). The game core never depends on them."""
