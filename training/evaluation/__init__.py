"""Evaluation of policies: ``consensus-eval`` (:mod:`.evaluate`), the training report
(:mod:`.report`), the statistics they share (:mod:`.stats`) and the figures (:mod:`.figures`,
:mod:`.beyond_figures`)."""
