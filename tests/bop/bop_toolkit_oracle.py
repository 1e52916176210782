"""Slow, loop-by-loop restatement of the BOP toolkit's evaluation (eval_calc_errors.py, eval_calc_scores.py,
pose_matching.match_poses, score.calc_localization_scores / calc_pose_detection_scores / calc_ap).

Written from reading the toolkit, with plain dicts and Python loops and no vectorisation, so it can serve as an
oracle for the vectorised package code on small random problems.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np


# ------------------------------------------------------------------------------------------------ symmetries / errors
def rot(angle, axis):
    s, c = math.sin(angle), math.cos(angle)
    d = np.array(axis, np.float64)
    d = d / math.sqrt(d @ d)
    R = np.diag([c, c, c]) + np.outer(d, d) * (1.0 - c)
    d = d * s
    return R + np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])


def symmetries(info_json, step=0.01):
    disc = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    for sym in info_json.get("symmetries_discrete", []):
        m = np.reshape(sym, (4, 4))
        disc.append({"R": m[:3, :3], "t": m[:3, 3].reshape(3, 1)})
    cont = []
    for sym in info_json.get("symmetries_continuous", []):
        off = np.array(sym["offset"]).reshape(3, 1)
        n = int(np.ceil(np.pi / step))
        for i in range(n):
            R = rot(i * 2.0 * np.pi / n, sym["axis"])
            cont.append({"R": R, "t": -R.dot(off) + off})
    out = []
    for d in disc:
        if cont:
            for c in cont:
                out.append({"R": c["R"].dot(d["R"]), "t": c["R"].dot(d["t"]) + c["t"]})
        else:
            out.append(d)
    return out


def transform(pts, R, t):
    return (R.dot(pts.T) + t.reshape(3, 1)).T


def project(pts, K, R, t):
    P = K.dot(np.hstack((R, t.reshape(3, 1))))
    x = P.dot(np.hstack((pts, np.ones((len(pts), 1)))).T)
    x /= x[2, :]
    return x[:2, :].T


def mssd(Re, te, Rg, tg, pts, syms):
    pe = transform(pts, Re, te)
    return min(np.linalg.norm(pe - transform(pts, Rg.dot(s["R"]), Rg.dot(s["t"]) + tg.reshape(3, 1)), axis=1).max()
               for s in syms)


def mspd(Re, te, Rg, tg, K, pts, syms):
    pe = project(pts, K, Re, te)
    return min(np.linalg.norm(pe - project(pts, K, Rg.dot(s["R"]), Rg.dot(s["t"]) + tg.reshape(3, 1)), axis=1).max()
               for s in syms)


def dist_im(depth, K):
    xs, ys = np.meshgrid(np.arange(depth.shape[1]), np.arange(depth.shape[0]))
    px = (xs - K[0, 2]) / np.float64(K[0, 0])
    py = (ys - K[1, 2]) / np.float64(K[1, 1])
    return np.sqrt(np.multiply(px, depth) ** 2 + np.multiply(py, depth) ** 2 + depth.astype(np.float64) ** 2)


def visib(d_test, d_model, delta):
    diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    return np.logical_and(np.logical_or(diff <= delta, d_test == 0), d_model > 0)


def vsd(Re, te, Rg, tg, depth_test, K, delta, taus, diameter, renderer, obj_id):
    h, w = depth_test.shape
    de = np.asarray(renderer(obj_id, K, Re, te.reshape(3), w, h), np.float32)
    dg = np.asarray(renderer(obj_id, K, Rg, tg.reshape(3), w, h), np.float32)
    dt, dgd, ded = dist_im(depth_test, K), dist_im(dg, K), dist_im(de, K)
    vg = visib(dt, dgd, delta)
    ve = np.logical_or(visib(dt, ded, delta), np.logical_and(vg, ded > 0))
    inter, union = np.logical_and(vg, ve), np.logical_or(vg, ve)
    uc = union.sum()
    comp = uc - inter.sum()
    dists = np.abs(dgd[inter] - ded[inter]) / diameter
    if uc == 0:
        return [1.0] * len(taus)
    return [(np.sum(dists >= tau) + comp) / float(uc) for tau in taus]


def sphere_proj_overlap(radius, p1, p2):
    if p1[2] == 0 or p2[2] == 0:
        return False
    return np.linalg.norm((p1 / p1[2])[:2] - (p2 / p2[2])[:2]) < radius * (1.0 / p1[2] + 1.0 / p2[2])


# ------------------------------------------------------------------------------------------------ matching / scores
def match_poses(errs, th, gt_valid):
    errs_sorted = sorted(errs, key=lambda e: e["score"], reverse=True)
    matches, taken = [], []
    for e in errs_sorted:
        best_gt, best_err = -1, th
        for gt_id, err in e["errors"].items():
            if gt_valid[gt_id] and gt_id not in taken and err < best_err:
                best_gt, best_err = gt_id, err
        if best_gt >= 0:
            taken.append(best_gt)
            matches.append({"est_id": e["est_id"], "gt_id": best_gt, "score": e["score"]})
    return matches


def calc_ap(rec, pre):
    i = np.argsort(rec)
    mrec = np.concatenate(([0], np.array(rec)[i], [1]))
    mpre = np.concatenate(([0], np.array(pre)[i], [0]))
    for k in range(mpre.size - 3, -1, -1):
        mpre[k] = max(mpre[k], mpre[k + 1])
    vals = [np.max(mpre[mrec >= rt]) if np.any(mrec >= rt) else 0.0 for rt in np.linspace(0.0, 1.0, 101)]
    return float(np.mean(vals))


# ------------------------------------------------------------------------------------------------ whole evaluation
def evaluate(task, targets, scene_gt, scene_gt_info, scene_K, ests, infos, pts, im_width, depth=None, renderer=None,
             delta=15.0):
    """task 'bop19' / 'bop24'. targets: list of dicts; scene_gt[s][im] = list of {obj_id, R, t};
    scene_gt_info[s][im] = list of {visib_fract}; scene_K[s][im] = K; ests: list of dicts (file order);
    infos[obj] = models_info json dict; pts[obj] = [N, 3]; depth[s][im] = depth (for VSD)."""
    det = task == "bop24"
    if det:  # load_bop_results(max_num_estimates_per_image=100)
        by_im = defaultdict(list)
        for e in ests:
            by_im[(e["scene_id"], e["im_id"])].append(e)
        ests = [e for k in by_im for e in sorted(by_im[k], key=lambda x: x["score"], reverse=True)[:100]]
    t_org = {}
    for t in targets:
        if det:
            t_org.setdefault(t["scene_id"], {})[t["im_id"]] = t
        else:
            t_org.setdefault(t["scene_id"], {}).setdefault(t["im_id"], {})[t["obj_id"]] = t
    e_org = {}
    for e in ests:
        e_org.setdefault(e["scene_id"], {}).setdefault(e["im_id"], {}).setdefault(e["obj_id"], []).append(e)
    syms = {o: symmetries(infos[o]) for o in infos}
    types = ["mssd", "mspd"] + (["mssd_mm"] if det else (["vsd"] if renderer is not None else []))
    taus = list(np.arange(0.05, 0.51, 0.05))
    errs = {k: [] for k in types}  # flat over scenes (scene_id stored)
    for s, st in t_org.items():
        for im, im_t in st.items():
            gts, ginfo, K = scene_gt[s][im], scene_gt_info[s][im], scene_K[s][im]
            if det:
                im_t = {}
                for g in gts:
                    im_t.setdefault(g["obj_id"], {"inst_count": 0})["inst_count"] += 1
            for o, tgt in im_t.items():
                n_top = None if det else tgt["inst_count"]
                obj_ests = e_org.get(s, {}).get(im, {}).get(o, [])
                ranked = sorted(enumerate(obj_ests), key=lambda x: x[1]["score"], reverse=True)
                for est_id, e in ranked[slice(0, n_top)]:
                    per = {k: {} for k in types}
                    vis = {}
                    for gt_id, g in enumerate(gts):
                        if g["obj_id"] != o:
                            continue
                        vis[gt_id] = ginfo[gt_id]["visib_fract"]
                        d = infos[o]["diameter"]
                        m = (mssd(e["R"], e["t"], g["R"], g["t"], pts[o], syms[o])
                             if np.linalg.norm(e["t"] - g["t"]) < d else float("inf"))
                        per["mssd"][gt_id] = m / d
                        if det:
                            per["mssd_mm"][gt_id] = m
                        per["mspd"][gt_id] = 640.0 / im_width * mspd(e["R"], e["t"], g["R"], g["t"], K, pts[o], syms[o])
                        if "vsd" in types:
                            if sphere_proj_overlap(0.5 * d, e["t"], g["t"]):
                                per["vsd"][gt_id] = vsd(e["R"], e["t"], g["R"], g["t"], depth[s][im], K, delta, taus, d,
                                                        renderer, o)
                            else:
                                per["vsd"][gt_id] = [1.0] * len(taus)
                    for k in types:
                        errs[k].append({"scene_id": s, "im_id": im, "obj_id": o, "est_id": est_id, "score": e["score"],
                                        "errors": per[k], "gt_visib_fracts": vis})
    th = {"mssd": list(np.arange(0.05, 0.51, 0.05)), "mspd": list(np.arange(5, 51, 5)),
          "vsd": list(np.arange(0.05, 0.51, 0.05)), "mssd_mm": list(range(2, 21, 2))}
    obj_ids = sorted(infos)
    out = {}
    for k in types:
        settings = [(ti, c) for ti in range(len(taus)) for c in th[k]] if k == "vsd" else [(None, c) for c in th[k]]
        scores = []
        for tau_i, c in settings:
            matches = []
            for s, st in t_org.items():
                for im, im_t in st.items():
                    gts, ginfo = scene_gt[s][im], scene_gt_info[s][im]
                    valid = [True] * len(gts)
                    if not det:
                        valid = [False] * len(gts)
                        to_add = {o: t["inst_count"] for o, t in im_t.items()}
                        for gi in sorted(range(len(gts)), key=lambda i: ginfo[i]["visib_fract"], reverse=True):
                            o = gts[gi]["obj_id"]
                            if to_add.get(o, 0) > 0:
                                valid[gi] = True
                                to_add[o] -= 1
                    im_m = [{"scene_id": s, "im_id": im, "obj_id": g["obj_id"], "gt_id": gi, "est_id": -1, "score": -1,
                             "valid": valid[gi], "gt_visib_fract": ginfo[gi]["visib_fract"]}
                            for gi, g in enumerate(gts)]
                    for o in set(g["obj_id"] for g in gts):
                        e_im_o = [dict(e, errors={g: (v[tau_i] if tau_i is not None else v)
                                                  for g, v in e["errors"].items()})
                                  for e in errs[k] if e["scene_id"] == s and e["im_id"] == im and e["obj_id"] == o]
                        for mt in match_poses(e_im_o, c, valid):
                            im_m[mt["gt_id"]].update(est_id=mt["est_id"], score=mt["score"])
                    matches += im_m
            if not det:
                tars = sum(1 for m in matches if m["valid"])
                tps = sum(1 for m in matches if m["valid"] and m["est_id"] != -1)
                obj_r = {}
                for o in obj_ids:
                    ot = sum(1 for m in matches if m["valid"] and m["obj_id"] == o)
                    op = sum(1 for m in matches if m["valid"] and m["est_id"] != -1 and m["obj_id"] == o)
                    obj_r[o] = op / ot if ot else 0.0
                scores.append((tps / tars if tars else 0.0, obj_r))
            else:
                aps, ntar = {}, {}
                for o in obj_ids:
                    gt_ok, matched, ignore = [], set(), set()
                    for m in matches:
                        if m["obj_id"] != o:
                            continue
                        sig = (m["scene_id"], m["im_id"], m["obj_id"], m["est_id"])
                        if m["gt_visib_fract"] >= 0.1:
                            gt_ok.append(m)
                            if m["est_id"] != -1:
                                matched.add(sig)
                        else:
                            ignore.add(sig)
                    ntar[o] = len(gt_ok)
                    oe = [e for e in errs[k]
                          if e["obj_id"] == o and (e["scene_id"], e["im_id"], e["obj_id"], e["est_id"]) not in ignore]
                    oe = sorted(oe, key=lambda e: e["score"], reverse=True)
                    tp = np.array([(e["scene_id"], e["im_id"], e["obj_id"], e["est_id"]) in matched for e in oe], bool)
                    tpc, fpc = np.cumsum(tp), np.cumsum(~tp)
                    with np.errstate(invalid="ignore", divide="ignore"):
                        rec = tpc / float(len(gt_ok))
                        pre = tpc / (tpc + fpc)
                    pre[np.isinf(pre)] = 0.0
                    pre[np.isnan(pre)] = 0.0
                    aps[o] = calc_ap(rec, pre)
                scores.append((aps, ntar))
        if not det:
            out[k] = float(np.mean([r for r, _ in scores]))
            out[k + "_obj"] = {o: float(np.mean([ob[o] for _, ob in scores])) for o in obj_ids}
        else:
            ntar = scores[-1][1]
            per_obj = {o: float(np.mean([a[o] for a, _ in scores])) for o in obj_ids if ntar[o] > 0}
            out[k] = float(np.mean(list(per_obj.values())))
            out[k + "_obj"] = per_obj
    return out
