"""SAH-Drive, the scenario-aware hybrid planner, one small module per part.

:mod:`.config` (every constant), :mod:`.schedule` (which steps run when), :mod:`.learning` (the
diffusion proposals and the joint scoring), :mod:`.regulator` (the number of proposals),
:mod:`.fusion` (the fused trajectory), :mod:`.neuron` (the STDP neuron and the switching rules),
:mod:`.planner` (the per-call recipe).
"""
