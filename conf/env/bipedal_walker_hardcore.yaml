# BipedalWalkerHardcore-v3: stumps, pits and stairs; 2000-step episodes.
id: BipedalWalkerHardcore-v3
