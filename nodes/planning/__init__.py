"""Planning: demonstration segmentation, RRT* optimisation of the non-functional parts (paper IV.C, Algorithm 2),
ball-restricted local replanning (Fig. 5) and time parameterisation (toppra). Pure logic: no bus, no wall clock
(except measuring planning time for reported figures)."""
