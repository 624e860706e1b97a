"""The reference policy's training: the gait controller it is distilled from, DAgger collection and the fit.

- :mod:`~masq_deploy.training.gait_controller` (and its config): the teacher, a model-based controller that acts
  through a MASQ policy's interface.
- :mod:`~masq_deploy.training.episodes`: the collection episodes drawn from their seeds (gaits, commands, pushes,
  the robot's randomization).
- :mod:`~masq_deploy.training.dagger`: collection on the deployed loop, expert and student side by side.
- :mod:`~masq_deploy.training.student`, :mod:`~masq_deploy.training.recipe`: the network and its fit; the run's
  configuration and the policy's contract.
- :mod:`~masq_deploy.training.distill`: ``masq-deploy train-reference`` end to end (needs torch).

Episodes run on the evaluation's lockstep rig (:mod:`masq_deploy.evaluation.rig`), and the exported policy is
scored on its table; the evaluation does not depend on anything here.
"""
