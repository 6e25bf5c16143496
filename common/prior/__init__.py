"""The motion prior: the one feature extractor (dynamics and kinematic windows), the LSGAN discriminator,
the Dynamics Reward baseline and the policy-window replay."""
