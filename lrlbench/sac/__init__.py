"""The Soft Actor-Critic engine: a shared multi-head actor, per-task critics and buffers.

It owns the learning step and the interface lifelong methods plug into: ``agent``
(``SACAgent``, the entry point, and the public surface methods use: ``autocast``,
``actor_loss``, ``past_actor_loss``, ``buffers``, ``generator``), ``hooks`` (``Method``,
``TaskContext``: the hook interface), ``networks`` (``Actor``, ``ActorSpec``, ``TwinQ``,
``StackedTwinQ``), ``replay`` (``ReplayBuffer``, ``Batch``), ``precision`` (the arithmetic
precision of a run: fp32, or bf16 where the hardware has it) and ``config`` (``SACConfig``). It
imports nothing from ``lrlbench.methods``: methods depend on the engine, never the reverse.
Nothing is re-exported here, so importing one module never drags in the others.
"""
