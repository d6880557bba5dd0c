"""rehyb_envs: gymnasium environments of rehyb-torch (installed from the ``envs/`` folder).

Importing this package registers every environment under the ``rehyb`` namespace.
"""
