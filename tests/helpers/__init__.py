"""Helpers shared by the test modules (imported as ``tests.helpers.<module>``; no test module imports another).

- ``tiny``: tiny hand-made model inputs and configs (2 cameras around a 32 x 32 x 8 grid);
- ``nerf``: the NeRF tests' toy rig, batch and small branch;
- ``sync_counter``: counting host syncs (patched ``torch.Tensor`` read-backs);
- ``engine_data``: the engine tests' tiny on-disk dataset, configs and finished runs;
- ``engine_cli``: ``python -m hybridocc ...`` subprocess helpers with one thread;
- ``faults``: the fault-injection tests' in-process CLI capture and assertions;
- ``predict``: tiny untrained checkpoints of every preset and the real key frame, for the predict tests;
- ``fixtures``: paths of the fixture files (the nuScenes key frame's log and files);
- ``bench_scripts``: loading a script of benchmarks/ as a module;
- ``gloo``: small functions on 2 gloo processes, one spawn for several of them.
"""
