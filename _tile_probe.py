import time
import numpy as np
def run_tiles(store, tids, model, out):
    from processing.store import StoreWriter
    from processing.distance import compute_distance_map, DistanceParams
    w = StoreWriter(out)
    tr = tc = tw = 0
    for tid in tids:
        t = time.perf_counter(); cloud = store.read_tile(tid); ids = store.point_ids(tid); tr += time.perf_counter() - t
        t = time.perf_counter(); r = compute_distance_map(cloud, model, DistanceParams()); tc += time.perf_counter() - t
        t = time.perf_counter(); w.write_tile(tid, cloud.with_field("distance", np.asarray(r.distance)), ids); tw += time.perf_counter() - t
    return tr, tc, tw
