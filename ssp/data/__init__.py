"""Layer 1, data: ETH/UCY recordings and splits (:mod:`.ethucy`), protocol and training windows
(:mod:`.windows`), semantic scene bundles (:mod:`.semantics`) and their definition files
(:mod:`.scene_def`, ``ssp scene``).
"""
