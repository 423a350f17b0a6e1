"""The paper's Section 4 studies (eig, mppt, fault, cct): each a module with its config dataclass, its runner and a markdown page of its choices and results."""
