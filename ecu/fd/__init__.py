"""Fault-diagnosis estimators (paper Sec. 3.1.1, 3.2.1, 3.2.2) and the chi-square supervisor."""
