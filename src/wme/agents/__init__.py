"""Agents: soft actor-critic (``wme.agents.sac``), used online in real environments and
offline inside a learned model."""
