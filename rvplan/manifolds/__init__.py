"""Riemannian manifolds: one file per space, behind the protocol of ``base.Manifold``."""

from .base import Manifold as Manifold
from .euclidean import SE2 as SE2
from .euclidean import Euclidean as Euclidean
from .hyperbolic import Hyperbolic as Hyperbolic
from .product import SE3 as SE3
from .product import FlatProduct as FlatProduct
from .product import Product as Product
from .so3 import SO3 as SO3
from .sphere import Sphere as Sphere

__all__ = ["Manifold", "Euclidean", "SE2", "SE3", "Sphere", "SO3", "Hyperbolic", "Product", "FlatProduct"]
