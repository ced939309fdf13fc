"""
The offline applications, above the bag layer (ROS-free).

* :mod:`elirl_ros.offline.learn` -- learn rewards from a bag with the engine's
  processing rule (``python -m elirl_ros.bag learn``);
* :mod:`elirl_ros.offline.generate` -- write task bags from the benchmark domains
  (``python -m elirl_ros.bag generate`` / ``synth``), with the one task-bag writer;
* :mod:`elirl_ros.offline.cli` -- the ``python -m elirl_ros.bag`` command line.

They use the bag layer (:mod:`elirl_ros.bag`), the records conversion
(:mod:`elirl_ros.convert`), the engine and the domains; nothing below imports them.
"""
