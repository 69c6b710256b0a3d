"""How much of the bare training step's rate ``wme.models.fit`` keeps: interleaved rounds in one process.

Each round times one epoch-length scan (371 steps) of the fused bf16 ensemble step on random minibatches
(``wme.models.objective._make_steps``, the step ``fit`` runs) and then a 3-epoch ``wme.models.fit`` on the first
100,000 rows of hopper-medium (7 x 4 x 200 SiLU, batch 256, bf16, patience off), and prints both rates in rows/s
and their ratio; interleaving cancels most of the machine's drift.

    WME_DATA_DIR=... .venv/bin/python benchmarks/ensemble_fit_vs_step.py
"""

import time, sys, dataclasses, jax, jax.numpy as jnp, numpy as np
sys.path.insert(0,"benchmarks")
import ensemble_epoch as ee
from wme import models
from wme.models import objective as obj
from wme.models.config import mopo_model_config
import wme.data as wd
data=ee.first_episodes(wd.load("hopper-medium"),100000)
cfg=mopo_model_config(precision="bf16", max_epochs=3, patience=10**6, epochs_per_chunk=1)
models.fit(jax.random.PRNGKey(0),data,dataclasses.replace(cfg,max_epochs=1))
S,A,D=11,3,12; E,B,T=7,256,371
model=models.init_ensemble(jax.random.PRNGKey(0),S,A,cfg)
step,_,opt=obj._make_steps(model,cfg,None)
rng=np.random.default_rng(0); Nn=95000
x=jnp.asarray(rng.normal(size=(Nn,S+A)).astype(np.float32)); y=jnp.asarray(rng.normal(size=(Nn,D)).astype(np.float32)); w=jnp.ones((Nn,))
idx=jnp.asarray(rng.integers(0,Nn,size=(T,E,B)))
@jax.jit
def run(p,s,idx):
    def body(c,ib):
        p,s=c; p,s,_=step(p,s,x[ib],y[ib],w[ib]); return (p,s),None
    return jax.lax.scan(body,(p,s),idx)[0]
p,s=run(model.params,opt.init(model.params),idx); jax.block_until_ready(p)
for r in range(4):
    t=time.perf_counter(); p,s=run(p,s,idx); jax.block_until_ready(p); st=T*B/(time.perf_counter()-t)
    t=time.perf_counter(); m,h=models.fit(jax.random.PRNGKey(r),data,cfg); jax.block_until_ready(m.params); dt=time.perf_counter()-t
    ft=h.num_train*h.epochs/dt
    print(f"round {r}: step {st:,.0f} rows/s (one epoch-length scan), fit {ft:,.0f} rows/s, ratio {ft/st:.3f}", flush=True)
