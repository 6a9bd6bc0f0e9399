"""CereVLA models: H5 (ridge, numpy/sklearn only), the governor, and the torch models (FRR, RSSM).

Modules that need torch import it themselves, so the H5 scorer and the governor load on a
deploy machine without it.
"""
