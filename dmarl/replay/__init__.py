"""Replay, verification, what-if rewards and validation of recordings.

- :mod:`dmarl.replay.fold`: mission state as a pure fold over the events (visit counts,
  descriptor database, returns) and the divergences from the logged values.
- :mod:`dmarl.replay.verify`: the policy and render oracles of ``--verify``.
- :mod:`dmarl.replay.whatif`: returns under another reward config.
- :mod:`dmarl.replay.replayer`: one pass over a recording combining the above.
- :mod:`dmarl.replay.doctor`: structural validation (``dmarl doctor``).
"""
