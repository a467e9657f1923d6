"""The Meta-World benchmark (v3, on MuJoCo): where policies are measured.

It owns the tasks, scripted experts and disturbances, the MuJoCo robot of the real-time runner
(:mod:`~elasticflow.benchmark.metaworld`), the instruction phrasings
(:mod:`~elasticflow.benchmark.instructions`), recording demonstrations
(:mod:`~elasticflow.benchmark.demos`: ``elasticflow data``), closed-loop evaluation of a
checkpoint or a baseline (:mod:`~elasticflow.benchmark.evaluate`: ``elasticflow eval``) and the
real-time runner on a task (:mod:`~elasticflow.benchmark.run`: ``elasticflow run``). It sits on
top and may import every other part; nothing outside it imports it.
"""
