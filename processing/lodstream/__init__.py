"""Out-of-core level of detail: node hierarchies read on demand (docs/level-of-detail.md).

A *node source* (a tile store's LOD, a COPC file) describes its points as a tree
of nodes with bounds, counts and point spacing (:class:`nodes.LodNodes`) and reads
any node's rows on request. :func:`select.select_nodes` picks the nodes a camera
needs within a point budget; :class:`cache.NodeCache` keeps what was read under a
memory budget, least recently used out first. Nothing here holds a whole project.
"""
