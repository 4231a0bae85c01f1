"""A bounded per-process cache of design results, keyed by everything a design depends on.

A study's cases share their design model (the design is made on the nominal mill, the plants
differ), so each case of a gain-scheduled controller redoes the same few designs: one per strip
configuration it meets (head bite, tail-out).  :data:`DESIGNS` keeps a design that was computed in
this process with the same inputs, and :data:`TRIMS` the operating points the gain scheduling
designs at, so that the second and later cases of a worker get them without a Riccati solve or a
trim.  The keys, the cache class and the trims live in :mod:`vibctl.plant.result_cache` (the loop's
parts use them too) and are re-exported here.

A key holds the design model's numbers (:func:`model_key`: its :class:`~vibctl.plant.params.MillParams`
field by field, and the names and scales the model was built with), the operating point (every
array of the :class:`~vibctl.plant.trim.Trim`, byte for byte), the sample time and the designer's
settings (:func:`value_key` of each); a float enters by its exact ``repr``, an array by its dtype,
shape and bytes, so that two keys are equal only when a design made from them is the same bit for
bit.  A value that has no exact key (an object of a type :func:`value_key` does not know) makes
the call uncached.  What is returned is shared between callers and read only: every array of it
(and of its trim and linearization) has ``writeable`` off, so a caller that writes into one gets a
``ValueError`` instead of changing the next case's design.  A design that fails raises as before
and is not stored.
"""

from __future__ import annotations

from vibctl.plant.result_cache import (TRIMS, DesignCache, Uncacheable, cached_trim, model_key, read_only,
                                      read_only_trim, value_key)

__all__ = ["DesignCache", "DESIGNS", "TRIMS", "Uncacheable", "value_key", "model_key", "read_only", "read_only_trim",
           "cached_trim"]


#: the designs of this process (controllers' gains per operating point; LQRController.design_at); a
#: csp-f2-f4 design holds 45 kB (lqr-drive) to 57 kB (lqr-tension) of arrays: 256 of them ~15 MB
DESIGNS = DesignCache(maxsize=256)
