"""The container image: build it (``python -m tools.image.build``, ``make image``) and run it as
the Kubernetes Deployment does, compared with the checkout (``python -m tools.image.check``,
``make image-test``). docs/operations.md, "The image"."""
