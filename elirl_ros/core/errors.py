"""
The package's exception and warning bases (numpy-free, importable from every layer).

Every error elirl_ros raises on purpose derives from :class:`ElirlError`, and every
warning it issues from :class:`ElirlWarning`, besides the built-in class that says
what kind of error it is (``ValueError`` for bad input, ``OSError`` for files, ...).
So ``except ElirlError`` catches everything the package reports and nothing else,
while ``except ValueError`` keeps working where it did:

============================  =======================================================
class                         raised for
============================  =======================================================
``FitError``                  a base learner cannot fit (``core.base``)
``NotNegativeDefiniteError``  AME-IRL at a reward with no Laplace model (``core.ameirl``)
``LassoKKTError``             a lasso solution fails its optimality check (``core.lasso``)
``StateFileError``            a saved state file is corrupt or of another format
                              (``core.io``; ``ELIRLStateError``, ``CrossDomainStateError``)
``KnowledgeBaseError``        a knowledge base cannot be loaded, saved or locked
                              (``engine``; ``KnowledgeBaseLockedError``, ``FitterStateError``)
``UnknownTaskError``          a query for a task the learner does not hold (``engine``)
``DemoRejected``,             a demonstration or fit the engine refuses, with its reason
``FitRejected``               (``engine``)
``LogError``                  a damaged update log (``engine.journal``)
``BagError``                  a bag that cannot be read or written (``bag``; its
                              subclasses), ``CdrError`` and ``SchemaError`` for messages
``ReplayError``               a replay that cannot proceed (``node.replay``)
============================  =======================================================

``test/test_errors.py`` checks that every exception and warning class the package
defines derives from these.
"""

__all__ = ['ElirlError', 'ElirlWarning']


class ElirlError(Exception):
    """Base of every error elirl_ros raises on purpose."""


class ElirlWarning(UserWarning):
    """Base of every warning elirl_ros issues (``ConvergenceWarning``, ...)."""
