"""Raters: the programmed noisy expert, a terminal rater and a web rater; the rating store."""
