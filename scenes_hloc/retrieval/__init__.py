"""Global image descriptors for retrieval: NetVLAD (Pitts30k weights) and a weight-free default.

Every model maps ``{"image": [1, 3, H, W] RGB in [0, 1]}`` to ``{"global_descriptor": [1, D]}``
(L2-normalised), as hloc's global extractors do.
"""
