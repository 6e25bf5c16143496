"""Reference generation: SRBD trajectory optimisation, the dynamics-window dataset D_dyn and its solver
workers, the kinematic (AMP) reference."""
