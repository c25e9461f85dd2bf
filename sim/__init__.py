"""The simulated cell: robot and scene description built from parameters in one place (`sim.cell`), shared by the
sim (`sim.robot`), the depth camera's renderer and the planners' collision model (`sim.collision`).

This package file imports nothing on purpose: importing ``mujoco`` here would fix its GL backend before a renderer
(`sim.camera`) can choose one.
"""
