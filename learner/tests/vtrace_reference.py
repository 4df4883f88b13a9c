"""Reference numbers for learner/src/train/a3c.rs `vtrace_matches_the_numpy_reference`.

A numpy transcription of IMPALA's `vtrace.from_importance_weights` (deepmind/scalable_agent,
time-major, one batch row), where an episode end is a zero discount. Run:
    .venv/bin/python learner/tests/vtrace_reference.py
and paste VS_REF / PG_REF into the test.
"""
import numpy as np

gamma = 0.9
terminated = np.array([0, 0, 1, 0, 0], dtype=np.float64)
rewards = np.array([0.1, -0.2, 1.0, 0.0, 0.5])
values = np.array([0.5, 0.4, 0.8, -0.1, 0.3])
bootstrap_value = 0.7
behaviour = np.array([-1.2, -0.7, -2.0, -0.3, -1.0])
target = np.array([-0.9, -1.1, -1.5, -0.2, -1.6])

discounts = gamma * (1.0 - terminated)
log_rhos = target - behaviour
rhos = np.exp(log_rhos)
clipped_rhos = np.minimum(1.0, rhos)
cs = np.minimum(1.0, rhos)
values_t_plus_1 = np.concatenate([values[1:], [bootstrap_value]])
deltas = clipped_rhos * (rewards + discounts * values_t_plus_1 - values)

acc = 0.0
vs_minus_v = np.zeros_like(values)
for t in reversed(range(len(values))):
    acc = deltas[t] + discounts[t] * cs[t] * acc
    vs_minus_v[t] = acc
vs = vs_minus_v + values
vs_t_plus_1 = np.concatenate([vs[1:], [bootstrap_value]])
pg_advantages = clipped_rhos * (rewards + discounts * vs_t_plus_1 - values)

fmt = lambda a: "[" + ", ".join(f"{x:.5f}" for x in a) + "]"
print("VS_REF:", fmt(vs))
print("PG_REF:", fmt(pg_advantages))
