"""Settings for the doctests of these pages (pytest collects ``docs/*.md``)."""
# TorchRL binds its console log handler to ``sys.stdout`` when it is first imported. Imported
# here, at collection, the handler writes outside the doctests' captured output; imported first
# inside an example, its INFO lines (a replay buffer's storage) would become that example's
# output and fail it when a page runs on its own (``pytest docs/rl.md``).
import torchrl  # noqa: F401
