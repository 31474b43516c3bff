"""Studies of the served risk: the labelled corpus, separation, correlation (SPEC section 10a)."""
