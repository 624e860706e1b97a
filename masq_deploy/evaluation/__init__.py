"""Scoring a policy on the scenario table, on the deployed control loop and the MuJoCo fake robot.

- :mod:`~masq_deploy.evaluation.scenarios`: the scenarios, their traces and metrics.
- :mod:`~masq_deploy.evaluation.rig` and :mod:`~masq_deploy.evaluation.randomization`: the lockstep rig and the
  robots it can be drawn as.
- :mod:`~masq_deploy.evaluation.lockstep`, :mod:`~masq_deploy.evaluation.hil`: the table in lockstep, and over DDS
  against ``masq-deploy sim`` in its own process; :mod:`~masq_deploy.evaluation.scoring` records and reports both.
- :mod:`~masq_deploy.evaluation.sweep`: repeated trials, how often a policy passes.

Nothing here needs torch: ``masq-deploy evaluate`` scores an exported ``.onnx`` file.
"""
