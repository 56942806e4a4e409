"""Index layout and sparse incidence matrices of the LP, built once per network.

Per-step quantities are flattened so that every constraint family is one
sparse matrix product over the whole horizon:

* a *layer* (r, d, l) has flat index m = (r * D + d) * G + l, M = R * D * G;
* an *edge layer* (e, d, l) has flat index (e * D + d) * G + l, E * D * G;
* an *EV layer* is a layer with l >= 1 (charging), listed in `ev_layers`;
* a *buffer layer* (o, d, l) has flat index (o * D + d) * G + l.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from mfd_model.network import Network


@dataclass(frozen=True, eq=False)
class IndexMap:
    R: int
    D: int
    G: int
    E: int
    O: int
    M: int
    edge_out: sp.csr_matrix  # (M, EDG): 1 where edge layer (e,d,l) leaves layer (src(e),d,l)
    edge_in: sp.csr_matrix  # (M, EDG): 1 where edge layer (e,d,l) enters layer (dst(e),d,l)
    edge_total: sp.csr_matrix  # (E, EDG): sums an edge's layers
    layer_region: sp.csr_matrix  # (R, M): sums a region's layers
    ev_layers: np.ndarray  # (V,) flat layer index of every (r, d, l >= 1)
    ev_to_layer: sp.csr_matrix  # (M, V): places EV layers into layers
    ev_region: sp.csr_matrix  # (R, V): sums a region's EV layers
    ev_release_to_g0: sp.csr_matrix  # (M, V): EV layer (r,d,l) -> layer (r,d,0)
    exit_layers: np.ndarray  # (D,) flat layer index of (d, d, 0)
    exit_to_layer: sp.csr_matrix  # (M, D)
    buffer_to_layer: sp.csr_matrix  # (M, O*D*G): admission at origin o -> layer (o,d,l)
    buffer_origin: sp.csr_matrix  # (O, O*D*G): sums an origin's buffer layers
    ev_group: np.ndarray  # (V,) group of each EV layer
    ev_region_index: np.ndarray  # (V,)
    edge_layer_src: np.ndarray  # (EDG,) flat layer index the edge layer leaves
    edge_layer_group: np.ndarray  # (EDG,)


def _sel(rows, cols, shape):
    rows = np.asarray(rows)
    return sp.csr_matrix((np.ones(len(rows)), (rows, np.asarray(cols))), shape=shape)


def build_index_map(net: Network) -> IndexMap:
    R, D, G, E, O = net.n_regions, len(net.destinations), net.n_groups, len(net.edges), len(net.origins)
    M = R * D * G
    layer = np.arange(M).reshape(R, D, G)
    e_idx = np.arange(E * D * G).reshape(E, D, G)
    src, dst = net.edges[:, 0], net.edges[:, 1]
    edge_src_layer = layer[src]  # (E, D, G)
    edge_dst_layer = layer[dst]
    EDG = E * D * G
    flat_e = e_idx.ravel()
    edge_out = _sel(edge_src_layer.ravel(), flat_e, (M, EDG))
    edge_in = _sel(edge_dst_layer.ravel(), flat_e, (M, EDG))
    edge_total = _sel(np.repeat(np.arange(E), D * G), flat_e, (E, EDG))
    layer_region = _sel(np.repeat(np.arange(R), D * G), np.arange(M), (R, M))
    ev_layers = layer[:, :, 1:].ravel()
    V = len(ev_layers)
    rr, dd, ll = np.unravel_index(ev_layers, (R, D, G))
    ev_to_layer = _sel(ev_layers, np.arange(V), (M, V))
    ev_region = _sel(rr, np.arange(V), (R, V))
    ev_release_to_g0 = _sel(layer[rr, dd, 0], np.arange(V), (M, V))
    exit_layers = layer[net.destinations, np.arange(D), 0]
    exit_to_layer = _sel(exit_layers, np.arange(D), (M, D))
    b_idx = np.arange(O * D * G).reshape(O, D, G)
    buffer_to_layer = _sel(layer[net.origins].ravel(), b_idx.ravel(), (M, O * D * G))
    buffer_origin = _sel(np.repeat(np.arange(O), D * G), b_idx.ravel(), (O, O * D * G))
    return IndexMap(
        R=R, D=D, G=G, E=E, O=O, M=M,
        edge_out=edge_out, edge_in=edge_in, edge_total=edge_total, layer_region=layer_region,
        ev_layers=ev_layers, ev_to_layer=ev_to_layer, ev_region=ev_region,
        ev_release_to_g0=ev_release_to_g0, exit_layers=exit_layers, exit_to_layer=exit_to_layer,
        buffer_to_layer=buffer_to_layer, buffer_origin=buffer_origin,
        ev_group=ll, ev_region_index=rr,
        edge_layer_src=edge_src_layer.ravel(), edge_layer_group=np.broadcast_to(np.arange(G), (E, D, G)).ravel(),
    )
