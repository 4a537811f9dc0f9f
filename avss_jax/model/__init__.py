"""The model layer: the quarter-car plant and its parameters (`params`, `plant`), the road inputs
(`roads`), the reference and its prefilter (`reference`), closed-loop poles (`poles`), the RK4
step (`rk4`), the ISO 2631 comfort filter (`comfort`) and the config schema (`schema`).

The bottom layer: it imports no other layer of the package (tests/test_layers.py).
"""
