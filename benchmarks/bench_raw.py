"""Raw footage as users have it: labels from frames only, against ground truth (prints only).

Sessions come from :func:`autolabel.synth.make_raw_session`: raw phone-camera frames holding
both mirror views (no ``views/``, no ``masks/``), in several scenes: ``flat`` (the easy
case), ``flat-noisy`` (the same with sensor noise σ 6, unlisted no-finger frames and the
finger leaving the view), ``desk`` (a wooden desk, the rest of the hand, a shadow),
``cluttered`` (changing app content, other fingers, unlisted no-finger frames in the middle,
a long press, noise, JPEG, motion blur) and ``photoreal`` (the cluttered scene's events in
24 frames, path traced by Mitsuba 3: shading, soft shadows, a glossy screen; needs the
``photoreal`` extra, and 1.7 s a frame on 2 cores at 16 samples per pixel); both
hands, thumb and index. All sessions are labelled together with
``autolabel.label.label_sessions``, from their frames alone, once per segmenter:

- ``built-in``: the background/skin segmenter, fitted on each session's own frames;
- ``learned``: a U-Net trained on ``--masks`` true masks (default 50) of *other* raw
  sessions (other seeds, the drag motion, every hand and digit, in ``--train-scenes``, by
  default the benchmark's scenes: a user trains on masks of their own setup);
- ``self-trained``: one round of :func:`autolabel.selftrain.self_train` from the learned
  model on the benchmark's own sessions (their good labels become pseudo-masks, no true
  mask of them), fine-tuning it on those beside the true masks it was trained on; then
  labelled again.

Columns: the segmenter's mask IoU against the true full-finger masks (finger frames, both
views), the share of finger frames accepted, the same of the finger frames whose tip is in
both views (the others are refused by design: a label needs both), the accepted labels'
tip error (median, p95), accepted labels more than 5 mm off, no-finger frames accepted (both must be 0), and
seconds per frame of the whole labelling (preprocessing and segmentation included).

    python benchmarks/bench_raw.py [--frames 48] [--scenes flat,desk] [--combos right-index]
                                   [--segmenters built-in,learned,self-trained] [--masks 50] [--group-norm G]
    python benchmarks/bench_raw.py --scenes photoreal --frames 24 --train-frames 24

Measured (2-core CPU, 48 frames, 256 px). Built-in, all 16 sessions: flat IoU 0.96–0.97,
100 % accepted, median 0.53–0.70 mm; flat-noisy 0.93–0.95, 78–87 %, 0.54–0.99 mm; desk
index 0.76/0.83, 98 %, 0.47/0.56 mm; desk thumbs 11 %/60 %; cluttered refused (0 accepted,
with the reason); 0 labels > 5 mm, 0 no-finger frames accepted. Right index and thumb
(``--combos right-index,right-thumb``), learned on 50 in-domain masks (held-out IoU 0.85,
267 s), its outlines refined (``NetworkSegmenter.refine_px`` 3): mask IoU 0.54–0.98, 50–100 %
accepted, median 0.32–1.11 mm on flat, flat-noisy and desk index (2.44 desk thumb, 4.03 and
1.28 cluttered), **17 labels > 5 mm accepted** (desk thumb 9, cluttered 8); without the
refinement the same model gave median 1.08–3.60 mm and 29 labels > 5 mm. After one
self-training round (508 pseudo-masks, held-out IoU 0.92, 390 s): IoU 0.57–0.98, 60–100 %,
median 0.37–1.69 mm, 18 labels > 5 mm (desk thumb 14, cluttered 4); 0 no-finger frames
accepted by either. The desk thumb's bad labels: in its rear view, which sees the thumb
end-on, the learned mask takes in the curled fingers' knuckles beside the thumb's tip; the
rule puts the 2D tip at the bottom of that blob, 8–15 px off, the two views' axes are too
close to coplanar for the vertex correction, and the fit follows the tip consistently in both
views and in time; only the rear IoU (0.58–0.78 against ~0.85) shows it. All 16 sessions
(both hands; the same model): learned IoU 0.54–0.98, 16–100 % accepted, **44 labels > 5 mm** (left hands add flat/noisy
thumbs 6, desk thumb 8, cluttered 13); after one self-training round on all 16, IoU
0.61–0.98, 66–100 %, median 0.29–3.60 mm, **34 labels > 5 mm** (desk and cluttered thumbs
and cluttered indexes); 0 no-finger frames accepted. With ``QualitySettings.min_iou_segmented``
(0.65 on masks autolabel made, against 0.3): learned **30 labels > 5 mm** (flat left thumb
4 → 0, desk thumbs 17 → 13, cluttered 21 → 15), the built-in figures unchanged; replayed on
the self-trained round's fits, 34 → 25. With ``QualitySettings.min_confirming`` 3 (a fit
beside failures needs 3 passing neighbours) and ``max_ray_gap_mm_segmented`` 2 (2026-12-16,
the datasets of one run replayed through :func:`autolabel.quality.judge_track`, which
reproduces what ``label_sessions`` writes), all 16 sessions: learned 30 → 20 labels > 5 mm
(484 → 463 accepted), self-trained 25 → 21 (580 → 562), built-in 0 → 0 (448 → 447); on 16
sessions of another seed (``--seed 11``), not used to choose either: learned 72 → 56 (555 →
523), self-trained 30 → 14 (507 → 479), built-in 1 → 1 (417 → 415); 0 no-finger frames
accepted throughout. Then with ``InitSettings.typical_axis`` (labelled again): seed 11 learned
56 → 42 (527 accepted), built-in 1 → 0 (415); the benchmark's own learned 20 → 20 (462).
With the deeper U-Net (``NetworkSettings.channels`` ``(8, 16, 32, 64)``, 122 k parameters,
against ``(8, 16, 32)``; 258 s to train, held-out IoU 0.85 → 0.91), all 16 sessions: learned
IoU 0.63–0.98, 29–100 % accepted, median 0.20–2.46 mm, **20 → 2 labels > 5 mm** (489
accepted, against 462; the cluttered sessions' medians 1.3–4.7 → 0.8–2.5 mm); on the seed-11
sessions (the same model) 42 → 9 (532 against 527 accepted); but one round of self-training
from it then accepted 35 labels > 5 mm (21 before), most in desk sessions near the tap, where
the self-trained model's rear masks reach a few pixels below the tip (that session's own
pseudo-masks there look right; the cause is not found). A round now fine-tunes the learned
model (``SelfTrainSettings.tune``, 300 steps at a third of the rate) on its 950 pseudo-masks
beside the 50 true masks, instead of training a new one: self-trained **35 → 5 labels > 5 mm**
(551 accepted, against 580; the learned model's 489 and 2), mask IoU up on 11 of 16 sessions
and within 0.001 on the rest (cluttered 0.63–0.76 → 0.66–0.80), median 0.28–1.58 mm; 262 s
for the round. Measured outside the benchmark on the same sessions: fine-tuned on the
pseudo-masks alone 6 labels > 5 mm (556 accepted); trained anew with the 50 masks beside 20
(553); on the seed-11 sessions, fine-tuned from the same model with its masks, 9 → 5 (532 →
541 accepted). Pseudo-masks with the rest of the finger left out of the loss (only the
fitted phalanx and the background known) did no better: 8 (554) and 15 (563) on seed 11.
Until 2026-12-17 the printed hold-out IoU counted a pair of empty masks as 1 (no-finger
frames, a finger out of view), so the hold-out figures above run high; it is now over the
masks with a finger.

Photoreal (2026-12-17, ``--scenes photoreal --frames 24 --train-frames 24 --masks 100``; 4
sessions of 24 frames, 18 with a finger, 15 of them with the tip in both views): the built-in
segmenter is refused on every frame (the changing screen, as in the cluttered scene). Learned
on 100 masks of the 4 training sessions (297 s; hold-out IoU 0.81 on the masks with a finger):
mask IoU 0.66–0.83, 0–67 % accepted (0–80 % of the two-view frames), median 1.42–3.62 mm,
**3 labels > 5 mm** (left thumb). There both views' masks stop 15–18 px short of the tip,
which lies over dark keys and text, so the fit slides back along the finger the same way in
both views, and every check passes. After one self-training round: IoU 0.78–0.85, 28–67 %,
**5 > 5 mm** (right thumb, whose rear mask runs on past the tip onto a brick-coloured band
of the screen's content; elsewhere masks run onto the wooden desk's edge behind the tip). 0
no-finger frames accepted. The network underfits these scenes: on the frames of its own
training sessions its IoU is 0.80 / 0.79 (rear / top), on the test
sessions 0.86 / 0.68. Trained 1,500 steps instead of 600 (11 min, outside the benchmark):
0.85 / 0.83 on the training sessions and 0.87 / 0.79 on the test ones; labels 29 → 39 of 72
accepted, median 1.94 → 1.25 mm, 3 → 1 > 5 mm. But on the other scenes 1,500 steps overfit
the 50 masks (671 s; hold-out IoU 0.915 against 0.91): all 16 sessions 2 → 17 labels > 5 mm
(488 against 489 accepted), seed 11 9 → 11 (516 against 532). So the default stays at 600
steps; the targets (≥ 90 % accepted, ≤ 2 mm median, 0 wrong) are not met on photoreal
sessions.

The two labels > 5 mm of the learned model on all 16 sessions (2026-12-17, reproduced:
cluttered right thumb, frames 19 and 21, 489 accepted) come from a top-view mask that runs
past the tip as a flap over the screen's text lines: the top tip lands on the flap (8–10 px
off), and the vertex correction moves the rear tip with it (10–11 px). Checks tried on
these fits that did not separate them from the 457 accepted within 2 mm: the fitted
silhouette's IoU with the refined mask over the tip cap's disc (0.83 and 0.86; good labels
p5 0.88, p10 0.91), the network's uncertainty in a 12 px disc around the tip, the depth of
the refined mask's deepest convexity defect over θ (top 0.99 and 1.16 against a good p99
of 0.91, but rear good p99 1.44), and the mask's width near the tip over its width behind
it (1.03, 1.04 against a good maximum of 1.04).

Two checks on the end of each segmented mask, taken since (2026-12-17; the kept sessions of
the runs above labelled again with the same models, ``QualitySettings``
``max_tip_not_skin_segmented`` 0.3 and ``min_tip_width_segmented`` 0.65): the share of the
refined mask's pixels within a quarter of θ of the tip that do not look like skin (the flap
over text: 0.32 and 0.47 in the top view, good labels p99 0.05), and the mask's width a
quarter of θ behind the tip over the finger's (chosen on the seed-11 sessions, where 6 of
the 10 labels > 5 mm, cluttered indexes near the session's end, had top-view masks ending in
a spur over screen content of the finger's colour, 0.44–0.61, against 0.80 and more for the
418 within 2 mm). Seed 0, learned: **2 → 0 labels > 5 mm**, 489 → 483 accepted (rejected: 4.1,
5.2, 6.8 and 4.6 mm, and 1.9 and 2.0), median 0.66 → 0.65 mm, p95 2.19 → 2.02; seed 11:
**10 → 2** (the desk right thumb's knuckles, above, remain), 460 → 448 accepted (the 8 labels
> 5 mm, and 4 of 1.8–3.6 mm left unconfirmed beside them), median 0.80 → 0.78 mm, p95 2.73
→ 2.18. On the true masks of those 32 sessions and of 4 photoreal ones (24 frames, a
perfect segmenter), the width ratio is 0.75 or more on every frame; the skin share exceeds
0.2 on 2 cluttered and 8 photoreal frames of 1,344, all but one where the finger moves
20–75 mm a frame and motion blur smears its tip over the screen. On the 4 photoreal sessions
of ``--scenes photoreal --frames 24 --train-frames 24 --masks 100`` (learned, run again):
28 accepted, 6 labels > 5 mm, with or without the checks (with 0.2 instead of 0.3 for the
skin share, 27: a label 1.1 mm off had 0.27). Those 6 (left thumb, 13.6–15.2 mm) are masks
that stop short of the tip in both views, which neither check addresses; nor did the mask's
width 0.1θ behind its tip (a blunt end: 0.96–1.12 in the rear view against good labels up to
1.10).

A check on masks that stop short, taken since (2026-12-17, the same kept sessions and models
labelled again; ``QualitySettings.max_finger_past_tip_segmented`` 0.35): the share of the
pixels just past each 2D tip (outside the mask, ahead along the axis, within a quarter of θ)
whose chroma lies within 8 (CIELAB a*, b*) of the refined mask's median, in both views.
Photoreal, learned: **6 → 0 labels > 5 mm**, 28 → 22 accepted (the 6 bad ones, 0.43–0.93 in
both views; good labels 0.00); seeds 0 and 11: no row changed (483 and 448 accepted, 0 and 2
> 5 mm; good labels at most 0.13). True masks of the 36 sessions: 4 of 1,344 frames above
0.35, all cluttered (the screen's brown panels or the wood table just past the tip). Tried
first and not taken: the generic skin likelihood past the tip (37 of 248 cluttered true-mask
frames above 0.3 in both views), and the full CIELAB distance to the tip cap's colour (the bad
ones 0.20–0.37: lightness changes along a shaded finger).

``QualitySettings.min_iou_segmented`` raised from 0.65 to 0.72 after that (2026-12-17, the
same sessions and models labelled again): seed 11, learned, **2 → 0 labels > 5 mm** (the desk
right thumb's knuckles: rear IoU 0.68 and 0.71; the two were what chose the value), 448 → 438
accepted (the others lost: 0.4–3.0 mm), median 0.78 → 0.77 mm; seed 0, learned, 483 → 477
(1.1–4.4 mm lost), median 0.65 mm, p95 2.02 → 1.96; photoreal, learned, 22 → 17 (1.1–3.2 mm
lost), median 2.04 → 2.14 mm; the built-in segmenter on seed 11 has 7 of its 415 accepted
labels (0.3–1.2 mm) below 0.72 in a view. So every set above now has 0 labels > 5 mm.

Run again on another machine (2026-12-24, the same commands and seeds): seeds 0 and 11,
learned, reproduced row for row (477 and 438 accepted, 0 labels > 5 mm); photoreal did not
(hold-out IoU 0.80, 10 accepted, **1 label > 5 mm**: left index, 24.9 mm, the first frame
after the finger comes back into the top view at 74 mm a frame, motion blur along the finger;
both 2D tips 10–21 px off and the views agreeing). It passed the confirmation check on the
strength of a neighbour five frames back (8 mm off) that was itself unconfirmed. The check
now repeats until it leaves no fit unconfirmed: photoreal **1 → 0**, 10 → 7 accepted (the
two others lost: 2.3 and 1.7 mm), median 2.47 → 2.61 mm; seeds 0 and 11 learned, and seed
0 with the built-in segmenter (446 accepted): no row changed.
Training 1,500 steps instead of 600 tried again with every check above (the same sessions,
masks and seed): photoreal 7 → 28 accepted (39 % of the finger frames), mask IoU 0.50–0.83 →
0.73–0.86, median 2.61 → 1.60 mm, but **3 labels > 5 mm** (5.1–8.2 mm: a rear tip 9–17 px
off that both views agree on); seed 0 **0 → 9 labels > 5 mm** (7 in the desk right thumb),
477 → 453 accepted. So the default stays at 600 steps.
With the ``scaled-gn`` solver (2026-12-24; the same segmenters relabelling the same
sessions, old → new code): seed 0 learned (this run reproduced 477 accepted, 0 > 5 mm)
477 → 478 accepted but **1 label > 5 mm** (5.27 mm, a desk right index's last frame after
two failed ones: the same fit as before, 5.15 mm, which had been left unconfirmed only
because its confirmers' fits were noisier); with a fit also unconfirmed where its nearest
fitted neighbours before and after both failed, 474 accepted, **0 > 5 mm**, median 0.65 →
0.59 mm, p95 1.96 → 1.90; seed 0 built-in 446 → 444, 0 > 5 mm, median 0.63 → 0.61, p95
1.41 → 1.36; photoreal learned 7 → 7, 0 > 5 mm, median 2.61 → 2.71 mm. With that rule and
the default solver: seed 0 learned 477 → 474 (2.80, 1.58 and 1.52 mm lost), built-in
446 → 445 (0.82 mm lost), photoreal no row changed; 0 labels > 5 mm on each.

Tried and not taken (2026-12-24): the session's background as three more input channels of
the U-Net (the per-pixel median of 48 frames spread over the session, the same for training
samples and labelling; colour jitter and warp shared with the frame; a tenth of the samples
with the frame itself as background, as for a finger that dwells). The aim was the photoreal
top view, where the finger crosses a wood table of its own colour and the network misses
3,000–5,500 px of it. Photoreal (100 masks, 600 steps): hold-out IoU 0.82, the test
sessions' mask IoU rear / top 0.784 / 0.582 → 0.790 / 0.611, 7 → 6 accepted and **0 → 6
labels > 5 mm** (right thumb, 6.7–10.0 mm: its rear mask runs on past the tip onto the
screen, and the fit follows it 6 mm too low). Seed 0 (50 masks): hold-out IoU 0.907 → 0.901,
mask IoU 0.904 / 0.864 → 0.860 / 0.854 (flat thumbs' top views 0.76–0.80 → 0.91–0.94, but
cluttered 0.58–0.78 → 0.32–0.71, desk 0.81–0.97 → 0.72–0.94). The median is a poor
background here: the rest of the hand stays in view and is in it, the screen's content
changes, and in 24-frame sessions the finger covers much of its path for half the frames.

A seed no check was chosen on (2026-12-24, ``--seed 12 --segmenters built-in,learned``, the
default code): built-in 420 accepted, 0 labels > 5 mm, 0 no-finger frames; learned (50
masks, hold-out IoU 0.930) 435 accepted, median 0.28–3.39 mm, **2 labels > 5 mm**
(cluttered left index 7.07 mm, cluttered left thumb 5.19 mm), 0 no-finger frames. Both are
the last label of a passing run before failing frames, where the masks end a little shorter
each frame and the fit follows them in both views (the thumb's labels 1.6, 2.5, 4.3 and 5.2
mm; IoU 0.84–0.88, 2D tips 1–9 px from the fit's). Tried on them and not taken: requiring of
such edge labels (48 of the 435, 52 of seed 0's 474) that neither view's mask stop short
(``finger_past_tip`` ≤ 0.4 or 0.5): it caught the 5.19 mm label only, and took 2–4 good
labels of seed 0 (0.4–1.7 mm). Taken: such a fit is unconfirmed whenever the nearest fitted
frame before or after it failed its own checks (``QualitySettings.confirm_run_ends_segmented``,
once, on the fits' own verdicts). Labelled again (old → new, accepted, labels > 5 mm, median,
p95 in mm): seed 12 learned 435 → 403, 2 → 0, 0.71 → 0.68, 2.37 → 2.01; built-in 420 → 402,
0, 0.59, 1.62 → 1.68; seed 11 learned 436 → 418, 0, 0.76 → 0.75, 2.19 → 2.15; seed 0 learned
474 → 440, 0, 0.65 → 0.61, 1.95 → 1.90; built-in 445 → 422, 0, 0.62 → 0.61, 1.41 → 1.27;
photoreal 7 → 6, 0, 2.61 → 3.19; given noisy masks (the rule is off for them) unchanged.

Another seed no check was chosen on (2026-12-24, ``--seed 13 --segmenters built-in,learned``,
the code of 2dbeed5, with the rule above): built-in 429 accepted, median 0.59 mm, p95 1.56;
learned (50 masks) 347 accepted, median 0.58 mm, p95 2.17 (flat thumbs 35–72 %, desk thumbs
9–13 %, cluttered thumbs 0 %, mask IoU 0.47–0.75 there); **0 labels > 5 mm and 0 no-finger
frames accepted** by either. With the frames that the evidence rejects left unfitted
(``LabelSettings.fit_refused`` off), every kept set labelled again: the same accepted
frames on seeds 11, 12 and 13 (both segmenters), seed 0 built-in, photoreal and given masks;
seed 0 learned 440 → 437 (3 labels of 2.7–3.3 mm lost); 0 labels > 5 mm throughout; the
solver's steps 0.60–0.88× (photoreal 0.32×). Tried and not taken: the built-in segmenter's
masks refined as the network's (:func:`~autolabel.segment.refine_boundary`, 3 px): mask IoU
on seed 13's flat sessions 0.96 → 0.98, flat-noisy 0.94 → 0.95–0.97, accepted 429 → 449, 402
→ 404, 422 → 432 (seeds 13, 12, 0), median 0.59 → 0.49 mm (seed 13), but **2, 7 and 1 labels
> 5 mm**, all in flat-noisy sessions.
The cause (2026-12-24): GrabCut, free to shrink the outline, cuts the finger's shaded rim at a
tip that points toward the rear camera (flat-noisy index sessions, the second half); the
rear tip's chord direction (:func:`~autolabel.tips.chord_axis`, from 5–6 chords there) then
tilts 15–30°, the vertex correction moves the rear 2D tip 7–10 px inside the mask, both views
agree on that point (ray gap 0.2–0.6 mm), and the fit follows it. Taken since: the built-in
masks may only grow (``BackgroundSkinSegmenter.refine_px`` 3, :func:`~autolabel.segment.refine_boundary`
``grow_only``). 2D tips against the true ones, seeds 0, 12 and 13 (flat, flat-noisy and desk
sessions, 1,632 finger frames): rear tips more than 5 px off 11 → 26 refined freely, 11 → 13
grown only (flat-noisy), mean mask IoU flat 0.956 / 0.971 → 0.979 / 0.983 (rear / top),
flat-noisy 0.940 / 0.941 → 0.966 / 0.953, desk 0.816 / 0.688 → 0.828 / 0.693; with one
GrabCut iteration instead of two, the same within 0.002. Labelled again with one (all 16
sessions a seed): accepted 429 → 431, 402 → 401 and 422 → 421 (seeds 13, 12, 0), median
0.59 → 0.50, 0.59 → 0.51 and 0.61 → 0.46 mm, p95 1.56 → 1.69, 1.68 → 1.53 and 1.27 → 1.40 mm;
on seed 11, used for none of this: 379 → 389, 0.60 → 0.58, 1.49 → 1.52; **0 labels > 5 mm**
and 0 no-finger frames accepted on each (the worst accepted: 4.4 mm). With two iterations,
seed 12 had lost 12 desk index frames whose rear masks grew onto the wood (390 accepted).
Its cost, seed 13's sessions in one process (``jobs=1``), alternating twice: 9.58 and 9.82
frames/s before, 8.84 and 8.57 after; the masks stage 8.8, 8.4 → 21.0, 20.8 ms a frame.

A seed no check was chosen on (2026-12-25, ``--seed 14 --segmenters built-in,learned``,
e439956, an AMD EPYC machine): built-in 0 labels > 5 mm and 0 no-finger frames accepted (flat
IoU 0.98, 100 % accepted, median 0.30–1.66 mm; flat-noisy 76–80 %, 0.24–1.65 mm; desk 0–89 %;
cluttered refused). Learned (50 masks, hold-out IoU 0.890, lower than the 0.91–0.93 of other
seeds): **12 labels > 5 mm** (4.5–17.4 mm), all in the desk left index, 0 no-finger frames. Its
rear masks stop short where the fingertip hangs over the wood desk, which has its colour: in
frames 3–10 at the DIP joint (rear tips 8–13 px off), in frames 38–42 at the middle phalanx
(26–27 px off); the top view is right, the error lies along the rear view's epipolar line
(ray gap 0.1–1.2 mm), and the fit follows. Only the rear view's ``finger_past_tip`` shows it
(0.42–1.00; top 0.00), and one view does not separate: on the true masks of these 16 sessions
12 of 644 frames have 0.9 or more in one view (a right thumb's rear view pointing at the
desk, cluttered top views), and the built-in masks' good desk labels 0.41–0.78. Not fixed.

The thumb's tip cap modelled by a larger sphere (``TipSettings.tip_radius_factor_thumb``
0.40, against 0.34 for every digit; 2026-12-25), seed 14's 8 thumb sessions labelled again
(accepted, median, p95 in mm; the index sessions are unchanged by construction): built-in flat
right thumb 46 → 46, 1.66 → 0.95, 2.14 → 1.57; flat-noisy right thumb 36 → 37, 1.65 → 1.02,
2.69 → 2.41; learned (the same model) flat right thumb 46 → 46, 1.51 → 1.10, 2.52 → 2.10;
flat-noisy 35 → 37, 1.63 → 1.23; desk 10 → 10, 3.57 → 3.40; cluttered 8 → 10, 2.62 → 2.31;
the left thumbs' rows unchanged; 0 labels > 5 mm and 0 no-finger frames accepted before and
after.

The network's doubt (2026-12-25, this machine, the default code otherwise; each seed's own
model, labelled again with it): seed 14's model came out with hold-out IoU 0.931 here, not
0.890, and accepted 3 labels more than 5 mm off, not 12: a top mask stopping 16 px short of a
fingertip over the screen (11.6 mm; the network gave the missing part 0.2–0.5), and a rear
mask missing a thumb's shaded side at its first two frames (7.1 and 5.7 mm). The mean
probability just past the 2D tip (outside the mask, a quarter of θ ahead) separated only the
first (top 0.32 against a good maximum of 0.08; rear: good labels up to 0.55). Growing the
masks by hysteresis (``NetworkSegmenter.grow_above``: pixels above the value join where they
touch those above 0.5), accepted, median, p95 (mm), labels > 5 mm:

==========  =====================  =====================  =====================
grow_above  seed 14                seed 0                 seed 12
==========  =====================  =====================  =====================
0.5 (off)   389, 0.71, 2.33, **3**  432, 0.57, 1.73, 0     396, 0.66, 1.89, 0
0.3         392, 0.67, 2.02, 0      443, 0.56, 1.80, 0     386, 0.58, 1.66, **1**
0.2         —                       429, 0.53, 1.75, **1**  —
0.1         414, 0.59, 2.19, **7**  —                      —
==========  =====================  =====================  =====================

Mean mask IoU over seed 14's 16 sessions (both views): 0.844 at 0.5, 0.853 at 0.25, 0.858 at
0.1 (flat and noisy sessions +0.01–0.02). At 0.1 a desk thumb's rear mask grows down past its
tip onto the knuckles (7 labels 5–13 mm off). Seed 12's label at 0.3 (6.1 mm) is the first
frame after the finger comes back into the top view, whose fitted neighbour before it lay
beyond the half window. Taken: ``grow_above`` 0.3, and a fit beside a frame whose finger the
front end could not prepare (in one view only, or no tip) is unconfirmed like one beside a
failed fit (``QualitySettings.confirm_run_ends``), replayed on the datasets: seed 12 386 →
379, 0 labels > 5 mm, p95 1.50 mm; seed 14 392 → 385, p95 2.00; seed 0 443 → 436, p95 1.78.
Labelled again with both, against neither: seed 0 432 → 436, median 0.57 → 0.56 mm, p95 1.73
→ 1.73; seed 12 396 → 379, 0.66 → 0.57, 1.89 → 1.41; seed 14 389 → 385, 0.71 → 0.65, 2.33 →
1.99, **3 → 0 labels > 5 mm**; 0 no-finger frames accepted throughout. The built-in segmenter
(seed 0, the rule alone, replayed): 416 → 408 accepted, 0 labels > 5 mm before and after. The
growth costs 0.16 ms a view (connected components on 256²). What it costs: seed 12's
cluttered right thumb 19 → 0 accepted (grown rear masks of IoU 0.66–0.69, the rest then
unconfirmed). Photoreal (``--scenes photoreal --frames 24 --train-frames 24 --masks 100``; this
machine's model, hold-out IoU 0.757 of its grown masks against 0.80–0.81 before, not grown:
the hold-out IoU is of the masks the model makes): without the growth 5 labels accepted,
**all 5 more than 5 mm off** (left thumb frames 2–6, 9–14 mm: masks short in both views, 2D
tips 25–30 px off; the front-end rule changes nothing there); with it 0 accepted, 0 wrong:
frame 4's grown masks pass the both-views stop-short threshold (0.35 and 0.42 of
what lies past the tips looks like the finger, against 0.32 and 0.37), and its neighbours go
unconfirmed; a thin margin. One self-training round from seed 0's model (the 50 true masks
beside the pseudo-masks, the front-end rule on; the round and the labels after it with masks
grown or not): without the growth 425 → 479 accepted, median 0.53 mm, p95 1.73, 0 labels
> 3 mm; with it 436 → 476, 0.51 mm, p95 1.97, 5 labels of 3–5 mm; 0 > 5 mm and 0 no-finger
frames either way: after self-training the growth buys nothing here, and widens the tail.

Group normalisation in the U-Net (2026-12-25, ``--group-norm 4``: ``NetworkSettings.group_norm``,
groups of 4 channels after every convolution; the kept sessions and training masks of the
runs above, this machine). Photoreal (100 masks): hold-out IoU 0.757 → 0.867 (rear 0.91, top
0.85), the test sessions' mask IoU 0.69 / 0.79 / 0.55 / 0.62 → 0.82 / 0.84 / 0.66 / 0.66
(right and left index, right and left thumb), **0 → 18 of 72** finger frames accepted (both
indexes 50 %, the thumbs none: their masks still stop short or lose the rim), median 1.49 and
1.61 mm, but **1 label > 5 mm** (5.5 mm: the rear mask runs 8 px past the tip of a finger
hovering 20 mm above the glossy screen, at the first frames after it enters, and three
neighbours 3.8–4.8 mm off with it); 1.26× the training time (389 against 309 s). One
self-training round from it: 15 accepted, **0 > 5 mm**, mask IoU 0.73–0.85 (thumbs 0.73 and
0.79), medians 0.75 and 1.40 mm; a second round: 15, mask IoU 0.78–0.86, **1 > 5 mm**. On all 192
masks of the training sessions instead of 100: plain hold-out 0.855, 22 accepted, **4 > 5 mm**
(right thumb, 6.5–7.0 mm: its rear mask runs on past the tip onto the hand behind it, 14–16 px,
and both views follow);
normalised 0.870, 9 accepted (the left index, 0.78 mm median), 0 > 5 mm. Seed 0
(50 masks of the flat, desk and cluttered scenes): hold-out IoU 0.907 → 0.925 but the test
sessions' masks worse where the background is skin-toned (desk thumbs 0.91 / 0.83 → 0.78 /
0.79, desk right index 0.95 → 0.88) and **0 → 5 labels > 5 mm** (cluttered left thumb 2, desk
right thumb 3; 384 accepted against 436, median 0.61 against 0.56 mm, p95 3.18 against 1.73);
the first level left unnormalised: hold-out 0.904, **6** (cluttered), 390 accepted. One
self-training round from the normalised model: 458 accepted, median 0.52 mm, p95 2.41, **4 >
5 mm** (cluttered right thumb; the plain model's round above: 479, 1.73, 0). The normalised
network fits its training masks more closely (as 1,500 steps did above) and generalises
worse from 50 masks of other sessions; it stays off by default.

``--keep DIR`` keeps the sessions, datasets and models for a look.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from autolabel import synth
from autolabel.conventions import VIEWS
from autolabel.datasets import load
from autolabel.errors import SessionError
from autolabel.io import write_png
from autolabel.label import LabelSettings, label_sessions
from autolabel.segment import Sample, TrainSettings, load_samples, save_segmenter, train_segmenter
from autolabel.selftrain import SelfTrainSettings, self_train
from autolabel.session import MaskSource, open_session

BAD_MM = 5.0
COMBOS = (("right", "index"), ("left", "index"), ("right", "thumb"), ("left", "thumb"))
SEGMENTERS = ("built-in", "learned", "self-trained")


def scenes() -> dict[str, synth.RawScene]:
    """Return the benchmark's scenes: the presets, the issue's noisy flat case, and the photoreal one."""
    out = dict(synth.SCENES)
    out["flat-noisy"] = dataclasses.replace(
        synth.SCENES["flat"], noise_sigma=6.0, leading_empty=3, list_no_finger=False, leave_frames=10, jpeg_quality=85)
    # The cluttered scene's events in fewer frames: path tracing takes seconds a frame.
    out["photoreal"] = dataclasses.replace(synth.SCENES["cluttered"], leading_empty=2, middle_empty=2,
                                           trailing_empty=2, dwell_frames=4, leave_frames=6)
    return {k: out[k] for k in ("flat", "flat-noisy", "desk", "cluttered", "photoreal")}


def draw(path: Path, scene_name: str, hand: str, digit: str, motion: str, n: int, seed: int, size: int, spp: int):
    """One raw session of a :func:`scenes` scene (path traced for ``photoreal``)."""
    photoreal = synth.PhotorealSettings(spp=spp) if scene_name == "photoreal" else None
    return synth.make_raw_session(path, hand, digit, motion, n, scenes()[scene_name], seed=seed, view_size=size,
                                  photoreal=photoreal)


def make_sessions(names, combos, n: int, seed: int, size: int, tmp: Path, spp: int) -> dict[str, object]:
    """Write every (scene, hand, digit) session; return ``{name: truth}``."""
    return {f"{s}_{h}_{d}": draw(tmp / f"{s}_{h}_{d}", s, h, d, "tap", n, seed, size, spp)
            for s in names for h, d in combos}


def training_samples(n_masks: int, names, n: int, size: int, tmp: Path, spp: int) -> list[Sample]:
    """``n_masks`` true masks of raw sessions the benchmark does not label (other seeds, the drag motion)."""
    paths = []
    for name in names:
        for k, (hand, digit) in enumerate(COMBOS):
            truth = draw(tmp / f"train_{name}_{hand}_{digit}", name, hand, digit, "drag", n, 1000 + k, size, spp)
            open_session(truth.path)  # cuts the views out of the raw frames
            for j, v in enumerate(VIEWS):
                for i, stem in enumerate(truth.stems):
                    write_png(truth.path / "masks" / v / f"{stem}.png", truth.full_mask[i, j].astype(np.uint8) * 255)
            paths.append(truth.path)
    return load_samples(paths, max_masks=n_masks)


def mask_iou(session_path: Path, truth, segmenter) -> float:
    """Mean IoU of the segmenter's masks with the true full-finger masks (finger frames)."""
    s = open_session(session_path)
    masks, _ = MaskSource(s, segmenter).masks(s.stems)
    ious = []
    for i, stem in enumerate(s.stems):
        if truth.no_finger[i]:
            continue
        for j, v in enumerate(VIEWS):
            a, b = masks[v][stem], truth.full_mask[i, j]
            union = np.logical_or(a, b).sum()
            if union:
                ious.append(np.logical_and(a, b).sum() / union)
    return float(np.mean(ious)) if ious else float("nan")


def score(dataset: Path, truths: dict, segmenter, seconds: float) -> list[dict]:
    """One row per session of a dataset labelled from all of them."""
    d = load(dataset)
    rows = []
    for name, truth in truths.items():
        mine = d["session"] == name
        idx = np.array([truth.stems.index(f) for f in d["frame"][mine]])
        acc = d["accepted"][mine].astype(bool)
        finger = ~truth.no_finger[idx]
        err = np.linalg.norm(d["tip"][mine] - truth.tip[idx], axis=1)
        good = acc & finger
        # A label needs the tip in both views: a finger out of one view is refused by design.
        h, w = truth.full_mask.shape[-2:]
        both = np.all((truth.tip_2d[idx] >= 0) & (truth.tip_2d[idx] < [w, h]), axis=(1, 2)) & finger
        rows.append(dict(
            session=name, iou=mask_iou(truth.path, truth, segmenter), accepted=good.sum() / max(finger.sum(), 1),
            accepted_2v=(good & both).sum() / max(both.sum(), 1),
            med=np.median(err[good]) if good.any() else np.nan,
            p95=np.percentile(err[good], 95) if good.any() else np.nan,
            bad=int(np.sum(good & (err > BAD_MM))), empty=int(np.sum(acc & ~finger)), n_empty=int((~finger).sum()),
            spf=seconds / len(d["frame"]),
        ))
    return rows


def print_rows(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(f"{'session':28s} {'mask IoU':>8s} {'accepted':>9s} {'of 2-view':>9s} {'median':>7s} {'p95':>6s} "
          f"{'>5 mm':>6s} {'empty acc.':>10s} {'s/frame':>8s}")
    for r in rows:
        print(f"{r['session']:28s} {r['iou']:8.3f} {r['accepted']:9.1%} {r['accepted_2v']:9.1%} {r['med']:7.2f} "
              f"{r['p95']:6.2f} {r['bad']:6d} {r['empty']:>4d} of {r['n_empty']:<3d} {r['spf']:8.2f}")
    bad, empty = sum(r["bad"] for r in rows), sum(r["empty"] for r in rows)
    print(f"all sessions: {bad} labels > {BAD_MM} mm accepted, {empty} no-finger frames accepted (targets: 0, 0)",
          flush=True)


def labelled(truths: dict, out: Path, segmenter) -> tuple[Path, float]:
    t0 = time.perf_counter()
    label_sessions([t.path for t in truths.values()], out, LabelSettings(), segmenter=segmenter)
    return out, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48, help="frames a session (cluttered needs at least 48)")
    ap.add_argument("--scenes", default="flat,flat-noisy,desk,cluttered",
                    help=f"of {','.join(scenes())} (photoreal needs the photoreal extra)")
    ap.add_argument("--combos", default=",".join(f"{h}-{d}" for h, d in COMBOS))
    ap.add_argument("--segmenters", default=",".join(SEGMENTERS))
    ap.add_argument("--masks", type=int, default=50, help="true masks the learned segmenter trains on")
    ap.add_argument("--train-scenes", help="scenes of the learned segmenter's training sessions, all four combos "
                    "each (default: those of --scenes, as a user trains on masks of their own setup)")
    ap.add_argument("--train-frames", type=int, default=48, help="frames a training session")
    ap.add_argument("--steps", type=int, default=TrainSettings().steps, help="its training steps")
    ap.add_argument("--group-norm", type=int, default=TrainSettings().network.group_norm,
                    help="its NetworkSettings.group_norm (0: none)")
    ap.add_argument("--size", type=int, default=256, help="view size in px")
    ap.add_argument("--spp", type=int, default=16, help="photoreal samples per pixel")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, help="keep the sessions, datasets and models in this folder (default: "
                    "a temporary folder, removed)")
    args = ap.parse_args(argv)
    combos = [tuple(c.split("-")) for c in args.combos.split(",")]
    chosen = [k for k in scenes() if k in args.scenes.split(",")]
    trained_on = [k for k in scenes() if k in (args.train_scenes or args.scenes).split(",")]
    wanted = args.segmenters.split(",")
    if unknown := set(wanted) - set(SEGMENTERS):
        ap.error(f"unknown segmenters {sorted(unknown)}; choose from {SEGMENTERS}")
    tmp = args.keep or Path(tempfile.mkdtemp(prefix="bench_raw_"))
    tmp.mkdir(parents=True, exist_ok=True)
    print(f"jax {jax.__version__} on {jax.devices()[0]}; {args.frames} frames a session, views {args.size} px; "
          f"bad = more than {BAD_MM} mm")
    t0 = time.perf_counter()
    truths = make_sessions(chosen, combos, args.frames, args.seed, args.size, tmp, args.spp)
    print(f"{len(truths)} sessions drawn in {time.perf_counter() - t0:.0f} s", flush=True)
    if "built-in" in wanted:
        print_rows("built-in segmenter", _pass(truths, tmp / "builtin.parquet", None))
    if "learned" in wanted or "self-trained" in wanted:
        network = dataclasses.replace(TrainSettings().network, group_norm=args.group_norm)
        train = dataclasses.replace(TrainSettings(), steps=args.steps, network=network)
        samples = training_samples(args.masks, trained_on, args.train_frames, args.size, tmp / "train", args.spp)
        model, report = train_segmenter(samples, train, seed=args.seed)
        if args.keep:
            save_segmenter(model, tmp / "learned.model")
        print(f"\nU-Net {train.network} trained on {len(samples)} true masks of "
              f"{4 * len(trained_on)} other sessions ({', '.join(trained_on)}): "
              f"{report.seconds:.0f} s, held-out IoU {report.holdout_iou:.3f}")
        if "learned" in wanted:
            print_rows(f"learned segmenter ({len(samples)} masks)", _pass(truths, tmp / "learned.parquet", model))
        if "self-trained" in wanted:
            t1 = time.perf_counter()
            try:
                tuned, rounds = self_train([t.path for t in truths.values()], tmp / "self", segmenter=model,
                                           settings=SelfTrainSettings(train=train), seed=args.seed, masks=samples)
            except SessionError as e:
                print(f"\nself-training: {e}")
                return 1
            if args.keep:
                save_segmenter(tuned, tmp / "selftrained.model")
            r = rounds[0]
            print(f"\nself-training round: {r.accepted} of {r.frames} frames accepted with the learned model; "
                  f"fine-tuned on {r.samples} pseudo-masks and {r.masks} true masks, held-out IoU "
                  f"{r.holdout_iou:.3f}, {time.perf_counter() - t1:.0f} s")
            print_rows("after one round of self-training", _pass(truths, tmp / "selftrained.parquet", tuned))
    if not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


def _pass(truths: dict, out: Path, segmenter) -> list[dict]:
    dataset, seconds = labelled(truths, out, segmenter)
    return score(dataset, truths, segmenter, seconds)


if __name__ == "__main__":
    sys.exit(main())
