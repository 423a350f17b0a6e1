"""trainers: joins the plant (:mod:`envs`) and the controller library (:mod:`torchmpc`) into
online-adaptation experiments, logging and the command line."""
