"""The paper's Section 4 studies (eig, mppt, fault, cct) and the soak study: each a module with its config
dataclass, its runner and a markdown page of its choices and results. Every module of this package
is imported by ``trainers.registry.load_studies``; a study registers itself there
(``trainers.registry.register_study`` or ``register``), so a new study is one file here."""
