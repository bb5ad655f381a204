"""The stages, one module each: a typed config (validated in its `__post_init__`) and a
`Stage` object over it (`bevkit.stages.base`). `bevkit run` and each stage's command build
them the same way. Adding a stage = its module, and its class in `bevkit.stages.registry`.
(Nothing is imported here, so that a command loads only its own stage's dependencies.)"""
