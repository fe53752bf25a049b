"""Pure functional networks: layers, the instruction encoder, the RVT-2 multi-view transformer, action heads, the policy."""
