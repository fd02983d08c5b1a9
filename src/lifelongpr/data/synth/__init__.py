"""Synthetic lifelong place-recognition benchmark: procedural worlds and simulated LiDARs.

Public API: :func:`generate_domain`, :func:`generate_protocol`, :data:`DOMAINS`, :data:`PROTOCOLS`,
:data:`SCALES` (the one table of sizes), and :func:`bev_descriptor` (a handcrafted bird's-eye
histogram used to show that the domain shift is real). ``lifelongpr generate`` is the command line.
"""

from .descriptor import bev_descriptor, descriptor_recall, domain_shift_matrix
from .domains import DOMAINS, PROTOCOLS, SCALES, Capture, DomainSpec
from .generate import generate_domain, generate_protocol, plan_domain
from .raycast import CASTERS, embree_available, make_caster
from .sensors import PLATFORMS, SENSORS
from .world import STYLES, build_world

__all__ = ["generate_domain", "generate_protocol", "plan_domain", "DOMAINS", "PROTOCOLS", "SCALES",
           "Capture", "DomainSpec", "bev_descriptor", "descriptor_recall", "domain_shift_matrix",
           "CASTERS", "embree_available", "make_caster", "PLATFORMS", "SENSORS", "STYLES",
           "build_world"]
