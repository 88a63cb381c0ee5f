"""Proxy Policy Steering: proxies, the two training stages and the steered sampler (paper Sec. 4)."""
