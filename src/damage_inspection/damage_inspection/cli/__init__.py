"""The ``damage-inspect`` command (:mod:`.main`): detect on a bag or point file, run the node
suite, make and convert scans, train and evaluate the model."""
