"""The model layer: the mission and the paper's radio and graph model. Uses only :mod:`controller.core`.

- :mod:`controller.model.mission`       the TOML mission: schema, validation, :class:`Mission`.
- :mod:`controller.model.radio`         path loss, gains, safety term, SIR, rates and their exact VJP.
- :mod:`controller.model.link_kernels`  the radio model's loops as numba kernels (no model of its own).
- :mod:`controller.model.spectral`      the Laplacians, lambda_2, the Fiedler vector and their sensitivities.
- :mod:`controller.model.maxflow`       the BS->UE max flow (line and mesh) and its min-cut subgradient.
"""
