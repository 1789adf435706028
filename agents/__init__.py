"""Stable-Baselines3 agents for the mk3s_gym environments (installed as ``mk3s_gym.agents``).

``train.py`` (``mk3s train``) learns the settings, ``evaluate.py`` (``mk3s evaluate``)
sets them against the analytical and the search tuner's.  Needs the ``rl`` extra.
"""
