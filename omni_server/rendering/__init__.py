"""Haptic rendering kernels (numba, no I/O): the part the user feels.

* ``geometry``  exact point/segment/triangle/plane geometry
* ``proxy``     the surface proxy (god-object) under up to three constraints
* ``force``     one tick: penalty force (paper section IV), damping, friction, field effects
* ``safety``    force limit, fault zeroing, ramps, velocity limit
* ``passivity`` time-domain passivity observer and controller
* ``layout``    the array layouts the scene hands to these kernels
"""
