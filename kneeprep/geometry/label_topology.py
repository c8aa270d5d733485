"""Topology repair of a label mask whose extracted surface has handles (surface stage,
``SurfaceParams.topology_repair``).

The surface is extracted first; only when it has genus > 0 are the tunnels of the mask
filled (:func:`kneeprep.geometry.mask_topology.fill_tunnels`, 6-connected foreground /
26-connected background: the Gaussian presmoothing opens a gap between two voxels that
share only an edge or a corner, so such a gap is a tunnel of the extracted surface) and the
surface extracted again.  Plugs are accepted smallest first within a volume budget
(``topology_max_added_fraction`` of the label's voxels); the rest of the tunnels are kept and
reported.
"""
from __future__ import annotations

import numpy as np

__all__ = ["surface_genus_components", "plan_plugs", "repair_label_topology"]


def surface_genus_components(faces: np.ndarray) -> tuple[int, int]:
    """(genus, components) of a closed triangulated surface (m, 3): with chi = V - E + F
    summed over its c components, genus = (2 c - chi) / 2."""
    from kneeprep.geometry.surfaces import euler_components

    chi, c, _ = euler_components(faces)
    return int((2 * c - chi) // 2), int(c)


def plan_plugs(mask: np.ndarray, spacing, max_added_voxels: float,
               avoid: np.ndarray | None = None):
    """Tunnel plugs of ``mask`` (bool (nx, ny, nz), spacing (3,) mm in the same order).

    ``avoid`` (bool, same shape): voxels the plugs should not take (other structures' labels):
    they are thinned away first, so a plug runs through them only where a tunnel cannot be
    closed otherwise (e.g. a hole in a cartilage sheet filled by the bone label is capped on
    the joint side instead of being plugged with bone voxels).

    Returns
    -------
    added : (nx, ny, nz) bool, the accepted plug voxels (smallest plugs first, total at most
        ``max_added_voxels``)
    sizes_added, sizes_left : lists of plug sizes [voxels] (plugs = 26-connected components of
        the voxels :func:`fill_tunnels` adds)
    """
    from scipy import ndimage

    from kneeprep.geometry.mask_topology import fill_tunnels

    # each 26-connected piece on its own box: thinning the box around several pieces would
    # join them (the result is one component)
    comp, ncomp = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    plugs = np.zeros_like(mask)
    for c, sl in enumerate(ndimage.find_objects(comp), start=1):
        box = tuple(slice(max(0, q.start - 2), min(n, q.stop + 2))
                    for q, n in zip(sl, mask.shape))
        piece = comp[box] == c
        allowed = None if avoid is None else ~np.asarray(avoid, bool)[box]
        filled = fill_tunnels(piece, spacing, fg26=False, allowed=allowed)
        plugs[box] |= filled & ~mask[box]
    lab, n = ndimage.label(plugs, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return np.zeros_like(mask), [], []
    sizes = np.bincount(lab.ravel())[1:]
    order = np.argsort(sizes, kind="stable")
    cum = np.cumsum(sizes[order])
    ok = order[cum <= max_added_voxels]
    keep = np.zeros(n + 1, bool)
    keep[ok + 1] = True
    left = np.setdiff1d(np.arange(n), ok)
    return keep[lab], sorted(int(x) for x in sizes[ok]), sorted((int(x) for x in sizes[left]),
                                                                reverse=True)


def repair_label_topology(sub: np.ndarray, surf, info: dict, spacing, params, extract,
                          others: np.ndarray | None = None, what: str = "label"):
    """Fill the tunnels of the cleaned, cropped mask ``sub`` when ``surf`` has genus > 0.

    Parameters
    ----------
    sub : (nx, ny, nz) bool, ITK index order; spacing : (3,) mm in the same order
    surf, info : the surface extracted from ``sub`` and its diagnostics
    params : SurfaceParams (``topology_repair``, ``topology_max_added_fraction``)
    extract : callable mask -> (TriSurface, info), the stage's extraction
    others : (nx, ny, nz) bool, voxels of other labels; avoided by the plugs when
        ``params.topology_plugs_avoid_labels``
    what : the structure's name in the RuntimeWarning given when handles are left

    Returns
    -------
    (TriSurface, info) with ``info["topology"]``: ``genus_before`` / ``genus_after``,
    ``components_before`` / ``components_after``, ``tunnel_plugs_found``, ``plugs_added`` (sizes
    in voxels), ``plugs_left`` (sizes), ``voxels_added``, ``volume_added_mm3``,
    ``added_fraction`` (of the mask's voxels), ``changed``.
    """
    g0, c0 = surface_genus_components(surf.faces)
    rec = {"method": params.topology_repair, "genus_before": g0, "components_before": c0}
    if g0 == 0:
        rec.update(changed=False, genus_after=g0, components_after=c0)
        info = dict(info, topology=rec)
        return surf, info
    nvox = int(np.count_nonzero(sub))
    avoid = others if params.topology_plugs_avoid_labels else None
    added, sz_add, sz_left = plan_plugs(sub, spacing, params.topology_max_added_fraction * nvox,
                                        avoid)
    n_add = int(np.count_nonzero(added))
    rec.update(tunnel_plugs_found=len(sz_add) + len(sz_left), plugs_added=sz_add,
               plugs_left=sz_left, voxels_added=n_add,
               volume_added_mm3=float(n_add * np.prod(np.asarray(spacing, float))),
               added_fraction=n_add / nvox,
               voxels_added_from_other_labels=0 if others is None else int(
                   np.count_nonzero(added & others)))
    if n_add == 0:
        rec.update(changed=False, genus_after=g0, components_after=c0,
                   warning=f"genus {g0} kept: every tunnel plug exceeds "
                           f"topology_max_added_fraction {params.topology_max_added_fraction}")
        import warnings

        warnings.warn(f"{what}: {rec['warning']}", RuntimeWarning, stacklevel=4)
        return surf, dict(info, topology=rec)
    surf2, info2 = extract(sub | added)
    g1, c1 = surface_genus_components(surf2.faces)
    rec.update(genus_after=g1, components_after=c1)
    if g1 >= g0:  # nothing gained: keep the label's own surface
        rec.update(changed=False, genus_after=g0, components_after=c0, genus_if_filled=g1)
        return surf, dict(info, topology=rec)
    rec["changed"] = True
    if g1 > 0:
        import warnings

        rec["warning"] = (f"genus {g0} -> {g1}: {len(sz_left)} tunnel plug(s) of "
                          f"{sum(sz_left)} voxels exceed topology_max_added_fraction "
                          f"{params.topology_max_added_fraction}" if sz_left else
                          f"genus {g0} -> {g1}: handles left that no plug closes")
        warnings.warn(f"{what}: {rec['warning']}", RuntimeWarning, stacklevel=4)
    return surf2, dict(info2, topology=rec)
