"""CarFormer: a block-attention GPT-2 policy / world model over slots, attributes or BEV codes."""
