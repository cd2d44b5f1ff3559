"""rvplan: variational multi-agent trajectory planning on Riemannian manifolds."""

from .manifolds import SE2 as SE2
from .manifolds import SO3 as SO3
from .manifolds import Euclidean as Euclidean
from .manifolds import Hyperbolic as Hyperbolic
from .manifolds import Manifold as Manifold
from .manifolds import Product as Product
from .manifolds import Sphere as Sphere

__version__ = "0.1.0"
