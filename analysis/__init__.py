"""Analysis: Wilson intervals, factorial decomposition, pairwise differences, figures."""
