"""The method of guidance.md, pure: no sockets, no clocks, no globals.

Equation numbers in brackets ([19]) are the paper's (Suresh and Ratnoo, "Time constrained UAV
formation generation using track guidance"), as restated in shared/spec/guidance.md.
"""
