"""Demonstration: the human arm-hand model, the synthetic operators, the data-glove emulator (Cobra IMUs + Liberty
tracker), the fusion IK of Eq. (1)-(3), the teleoperation mapping of IV.A, kinesthetic and pendant teaching, and the
`Demonstration` record they all end in. Pure logic: no bus, no wall clock; every random draw comes from a seed.

Modules: `hand_model` (pinocchio model shared by emulator and fusion), `operator` (subjects and their intended
paths), `glove` (device emulator), `fusion` (Eq. 1-3), `teleop` (mapping + robot IK + guards), `teaching`
(kinesthetic / pendant / teleoperation runs in the sim and the record; `teaching.teach_once(cell, method,
subject, seed)` is the one demonstration a study asks for), `bench`.
"""
