"""What eval.py is built on: the parts of the evaluation that are concepts of their own.

- `chamfer_search.py`: the pruned nearest-ground-truth search, the fast path of the protocol's
  dense reference (eval.nearest_gt_dense), tested equal to it;
- `consistency.py`: temporal consistency, this project's cAP and MapTracker's C-mAP;
- `inference.py`: a model over the validation scenes frame by frame, what eval.evaluate scores;
- `segmentation.py`: the BEV segmentation's IoU per class;
- `scene_maps.py`: a scene's predictions merged by track id into one map (the paper's Fig. 7);
- `diagnostics.py`: eval.py's probes (--jitter, --reset-every, --track-thr) and its run record
  (progress, figures, the routing statistics of Fig. 4).
"""
