"""Drifting-patient type-1 diabetes: simglucose's UVa/Padova model, batched.

Modules, from the pure model outwards:

* :mod:`~sltd_envs.glucose.params` — patient, sensor and pump parameters read from the
  installed simglucose package's CSV files (simglucose itself is never imported);
* :mod:`~sltd_envs.glucose.model` — the vectorized right-hand side, BG and risk;
* :mod:`~sltd_envs.glucose.integrator` — fixed-step RK4;
* :mod:`~sltd_envs.glucose.devices` — CGM noise, pump limits, random meals;
* :mod:`~sltd_envs.glucose.simulator` — N drifting patients advanced together;
* :mod:`~sltd_envs.glucose.env` and :mod:`~sltd_envs.glucose.vector_env` — the Gymnasium shells.

Nothing here is imported by ``import sltd_envs``: the other envs work without simglucose.
"""
