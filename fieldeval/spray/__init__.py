"""Monte Carlo spray deposition on a plant point cloud (Zhou et al. 2021, Eq 8-22, Fig 11-13).

Modules, one job each:

- ``droplets``  droplet source: spray patterns, diameters, exit speed; stain image -> directions (Eq 8-10)
- ``dynamics``  droplet motion under gravity, air drag and wind; exact exponential update (Eq 11-14)
- ``canopy``    crop point clouds: PLY/XYZ/CSV/NPY loading, a procedural cabbage, downsampling to a spacing
- ``hits``      path-segment versus point-cloud hit test (Eq 15-19, KD-tree)
- ``flight``    a droplet's lifecycle: fly until it lands on the ground, on the plant, or rests
- ``metrics``   deposition rate xi (Eq 20), coefficient of variation c_v (Eq 21-22), deposit maps
- ``sweep``     the paper's height x droplet-count experiment (Fig 11, ``SweepSpec``) and its output files
- ``figures``   Fig 11-13-style plots
- ``event_deposition``  deposition per spray event of a run (the ``deposition`` stage's work)
- ``cli``       ``fieldeval spray simulate``
"""
