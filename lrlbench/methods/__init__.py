"""Lifelong-learning methods, as plugins of the SAC engine's hook interface.

It owns the methods, one file each: the paper's ten (``sac``, ``oracle``, ``random``, ``l2``,
``ewc``, ``agem``, ``gem``, ``er``, ``clos``, ``apd``), four the field compares with (``mas``,
``packnet``, ``clonex``, ``multitask``) and the single-task ``reference``; the ``registry`` that
finds them by name (a new method is one more file, no edit elsewhere) and ``common``, the code
several methods share (episodic memories, the quadratic penalty, trunk-gradient taps, option
checks). A method is a ``lrlbench.sac.hooks.Method`` subclass and reaches the engine only
through its public surface; the engine never imports this package.
"""
