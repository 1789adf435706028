"""Packaged reference scores of the registered envs (one JSON file per env id; see :mod:`mk3s_gym.reference`)."""
