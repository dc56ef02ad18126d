"""The tools around the library, as RL Zoo is around SB3: the ``sb3-emix`` command line, the task
presets, run folders, comparisons, the Hugging Face Hub, marl-eval export, recordings, plots and
hyperparameter tuning.

The library (:mod:`sb3_emix`) imports nothing from here; ``import sb3_emix`` loads none of it.
"""
