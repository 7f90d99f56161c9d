"""The physics: what is flown and what flies at it, unknown to every controller.

* :mod:`~quadguard.model.rigid_body` - the 6-DOF quadrotor of Section II (eqs 1-6);
* :mod:`~quadguard.model.attacker` - attacker laws ``p_a' = v_a(Z_a)``;
* :mod:`~quadguard.model.disturbances` - the bounded disturbances N_1, N_2.

This layer imports nothing else of quadguard but :mod:`quadguard.errors`
(docs/architecture.md).
"""
