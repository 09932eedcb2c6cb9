"""Physical effects beyond eq 10 (frictions, extra stiffness, actuator lag, delay, gain, sensor bias, user
effects): one effect model for the whole engine.

Sign convention (the only one): an effect's generalised force ``F_eff`` (6,) stands on the LEFT-hand side of
eq 10, ``M ddq + C + G + F_K + F_B + F_fri + F_eff = u``, i.e. it is subtracted on the right. A positive
friction opposes the motion; an extra constant stiffness K adds ``K q`` (so ``-K q`` on the right, like F_K).
This holds for the catalog's compiled forces, user effects and the constant stiffness alike; the kernels'
``q_ext`` argument is an external force on the right (a disturbance), and `Model.rhs` passes
``q_ext - F_eff`` to them.

- `spec`: how an effect is described (`EffectSpec`, `ParamSpec`, `EffectError`, the output channels);
- `builtin`: the catalog (`CATALOG`) and the compiled force-type kernel (`effect_forces`, `FORCE_LAYOUT`);
- `active`: effects switched on (`ActiveEffect`) and user effects (`CustomEffect`, `custom_effect`, `EffectSet`);
- `compiled`: user effects compiled by numba into one cfunc the replay kernels call (`compile_forces`);
- `transforms`: the input effects (gain, lag, delay) as a series and as a stream (`InputTransform`);
- `plant`: `PlantEffects`, the effects acting on one plant, and how each kind reaches the model.
"""
