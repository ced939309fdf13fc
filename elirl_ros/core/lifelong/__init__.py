"""
The lifelong-learner seam: one protocol over every mode of ELIRL (issue 27).

==========================  ===================================================
module                      what
==========================  ===================================================
:mod:`.base`                :class:`LifelongBase`: what ELIRL and cross-domain
                            ELIRL share (records, one-hot rule, files)
:mod:`.encoders`            ELIRL's encoding modes (paper, direct, MAP)
:mod:`.readout`             reward read-outs (``L s``, shared-support refit)
:mod:`.solvers`             ELIRL's L-step solvers (exact Cholesky, warm-started
                            preconditioned conjugate gradients)
:mod:`.model`               :class:`LifelongModel` (``observe(task_id, fit,
                            data)``, ``theta``, save/load) and :class:`TaskData`
==========================  ===================================================
"""

from elirl_ros.core.lifelong.base import LifelongBase, TaskId
from elirl_ros.core.lifelong.encoders import (DirectEncoder, Encoder, MapEncoder,
                                              PaperEncoder, make_encoder)
from elirl_ros.core.lifelong.model import LifelongModel, TaskData, TaskDataLike
from elirl_ros.core.lifelong.readout import (BasisReadout, Readout, SupportReadout,
                                             make_readout)

__all__ = ['LifelongBase', 'TaskId', 'Encoder', 'PaperEncoder', 'DirectEncoder',
           'MapEncoder', 'make_encoder', 'LifelongModel', 'TaskData', 'TaskDataLike', 'Readout',
           'BasisReadout', 'SupportReadout', 'make_readout']
