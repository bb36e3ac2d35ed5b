"""mfi-drake: unified motion/force/impedance control on a simulated Franka Panda in Drake.

Implements Lin, Chen, Yao, "Unified Motion/Force/Impedance Control for Manipulators in
Unknown Contact Environments based on Robust Model-Reaching Approach", IEEE/ASME AIM 2021.
Equation numbers in docstrings refer to ``shared/paper/DIGEST.md``.
"""

__version__ = "0.1.0"
