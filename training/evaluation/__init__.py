"""Evaluation of policies: ``consensus-eval`` (:mod:`.evaluate`: scenarios; :mod:`.tasks`: benchmark
tasks), the training report (:mod:`.report`), the statistics they share (:mod:`.stats`) and the figures
(:mod:`.figures`, :mod:`.beyond_figures`)."""
