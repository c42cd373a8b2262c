"""Layer 4, the models, one package each; a model package never imports another one.
"""
