"""The benchmarks where policies are measured: Meta-World (v3) and LIBERO, on MuJoCo.

One suite protocol (:mod:`~elasticflow.benchmark.suite`; the suites by name in
:mod:`~elasticflow.benchmark.suites`) serves both: each suite owns its tasks, scripted experts
and initial states (:mod:`~elasticflow.benchmark.metaworld`, with the MuJoCo robot of the
real-time runner; :mod:`~elasticflow.benchmark.libero` and its privileged-state expert
:mod:`~elasticflow.benchmark.libero_expert`). On top: the instruction phrasings of Meta-World
(:mod:`~elasticflow.benchmark.instructions`), recording demonstrations
(:mod:`~elasticflow.benchmark.demos` and :mod:`~elasticflow.benchmark.libero_data`:
``elasticflow data``), closed-loop evaluation of a checkpoint or a baseline
(:mod:`~elasticflow.benchmark.evaluate`: ``elasticflow eval``) and the real-time runner on a
task (:mod:`~elasticflow.benchmark.run`: ``elasticflow run``). It sits on top and may import
every other part; nothing outside it imports it.
"""
