"""``wme bench peers``: wme's policy learning beside the offline RL algorithms a user would pick instead.

d3rlpy's TD3+BC, IQL and CQL (:mod:`~wme.bench.peers.algos`, each with its paper's settings) are trained on
wme's dataset files and evaluated exactly as ``wme train`` evaluates its policies
(:mod:`~wme.bench.peers.protocol`: the same episodes, env seeds and update counts); every (peer, dataset,
seed) cell is resumable (:mod:`~wme.bench.peers.cell`), the grid runs them in turn or in a process pool
(:mod:`~wme.bench.peers.grid`), and the report (:mod:`~wme.bench.peers.report`) puts them beside the cells of
``wme bench d4rl`` runs on the same data (:mod:`~wme.bench.peers.wme_rows`). Needs the optional extra
``pip install 'wme[fqe]'``.
"""
