"""The parameter server: wire protocol, gradient application, checkpoints, stats, metrics.

| module | role |
|---|---|
| ``protocol`` | message kinds, frames ``[kind, msgpack header, tensor buffer]``, validating codecs |
| ``client`` | ``ServerClient`` (workers: register/push/pull/heartbeat/report), ``StatsClient``, backoff |
| ``server`` | ``ParameterServer``: one flat float32 vector, one Adam, ROUTER + stats sockets |
| ``checkpoint`` | atomic checkpoints (weights, Adam state, version, counters), resume, ``load_weights`` |
| ``stats`` | per-worker and per-role counters, the live JSON snapshot, its text table |
| ``metrics`` | ``metrics.csv`` / ``episodes.csv`` (and TensorBoard when installed) in the run dir |
| ``options`` | TOML/YAML option files for ``pi-a3c server --options`` |
| ``schedule`` | the linear fall of a schedule over the run's clocks (learning rate, opponent lapse) |

Workers import ``protocol``, ``client`` and ``schedule`` only (no torch needed on that side of the wire).
"""
