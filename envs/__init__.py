"""envs: the numpy/scipy plant of torchmpc (a renewable power system with DFIGs and synchronous
machines). Never imports torch."""
