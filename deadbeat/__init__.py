"""deadbeat: terminal vibration control of fast, light robots.

The pipeline, one subpackage per layer::

    energy model (TOML) --models--> MechanicalModel --linearize--> ContinuousModel
                                                                   | discretize(dt)
    test-run log (CSV) --models.identify------------------------> DiscreteModel
                                                                   |
                        synthesis: deadbeat gains, N-step sequences, saturating feedback, C
                                                                   |
                        analysis: saturation, limit cycles, describing function, robustness
                                                                   |
    hardware: Rig (simulated | serial/TCP), sample loop, operator procedures --> logs

Each layer uses only the layers above it; ``deadbeat.cli`` is the command line.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
