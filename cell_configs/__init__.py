"""The shipped cell configs (installed as the ``mlmd_cell_configs`` package so that they are
found the same way from a clone and from a wheel): ``sim_cell.yaml`` is the embedded
default, the simulated cell; ``irb120_cell.yaml`` a template for a real IRB120 cell."""
