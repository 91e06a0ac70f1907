"""Data-driven reachability tube of the TRUE state on a k-d tree partition (any state dimension).

Partition: a k-d tree over the training states (`koopman_uq.tubes.partition`): every leaf holds at
least ``min_train`` training pairs and ``train_per_feature`` per feature of its model, and ``min_held``
held-out pairs, so the number of leaves follows the data (about ``pairs / min_train``), not
``(range / h)^n`` like a grid. In every leaf c a one-step model ``x+ ~ f_c(x, u) = Theta_c^T phi(x, u)``,
``phi = [x, x (x) u, u, u^2, 1, x_i x_j (i <= j)]`` (for a known input ``f_c(x) = M_c x + v_c +
(x^T H_co x)_o``, quadratic in x; ``xu_quadratic`` adds ``x_i x_j u_k``, so that ``H_c`` depends on u
too; ``x_quadratic=False`` drops the products: affine), is fit on the training pairs (with those of
``tube_data``, simulated under square waves and i.i.d. inputs, inside the training box) in the leaf
grown by ``pool`` x its width on every side (the step ``x+ - x``, by ridge regression on features
normalised to that region: `KDReachTube._ridge_fit`). With ``true_step`` (the system's step from any
state; `certify` passes it where it simulates) every leaf of a first partition of those pairs also
gets ``leaf_samples`` x ``min_train`` pairs from states uniform in it and inputs uniform in the input
box (half at its corners), and the partition, the models and their residual boxes are made on all of
them: where the trajectories are sparse the leaves are large and their pairs fill a corner of them,
so a model fit there extrapolates over the rest. With it too, every leaf beyond the training box
(the root extension, below) gets a model of its own (least squares on as many pairs of the step from
states uniform in it, and its residual box on them), where it would otherwise extrapolate its model
leaf's; one whose box is over twice the median of theirs is halved across its widest side and each
half fit anew, up to three times (`KDReachTube._beyond_fits`). With ``refine_held`` the leaves of that tree
(model leaves) are split further on the held-out states: below, "leaf" is such a finer leaf, and its
model and residual box are its model leaf's. Their residuals ``r = x+ - f_c(x, u)`` are enclosed in an
oriented box (the residuals' principal axes ``Q_c``): ``W_c = {o_c + Q_c y : |y_i| <= (1 + 2 m_c)
a_ci}``, ``a_c`` the half-widths of the residuals in that frame (at least 1% of the largest, and
1e-12 of the size of the residual's terms, above their rounding) and
``m_c`` the leaf's margin. With ``true_step`` (``leaf_corners``) the box also holds the model's residuals
at its model leaf's corners with the input box's, where a smooth residual peaks. With it too
(``corner_inputs``), every leaf also has a box ``W_cj`` for each corner ``j`` of the input box (a
square wave's or a saturated controller's input): of its model's residuals at that input alone,
validated on the held-out pairs there, and kept where it is smaller once widened (else ``W_c``).

Assumption (checked exactly by `KDReachTube.check_assumption`): whenever the true state ``x_k`` lies
in leaf c, the true residual ``x_{k+1} - f_c(x_k, u_k)`` lies in ``W_c`` (in ``W_cj`` where ``u_k``
is corner j); and the initial state is ``x0`` (or lies in the box ``x0_set``). Under it the true
state lies in a union of zonotope pieces.
A piece ``X`` steps with the model of the leaf r of its centre: for every leaf t its bounding box meets,

    x_{k+1} = f_r(x_k) + [(f_t - f_r)(x_k) + w_k]  in  f_r(X) (+) P,

where ``P`` is the box, in the frame ``Q_r``, that holds ``(f_t - f_r)(X n leaf_t) (+) W_t`` for every
such t (the difference is bounded both on the zonotope and on its bounding box cut by the leaf, and
the tighter kept). A quadratic map is bounded exactly to first order and soundly beyond:
``g(z + y) = g(z) + J_g(z) y + (y^T H_o y)_o``, the linear part carried exactly (the new generators
of a piece are ``J_r(c) G``), the remainder over ``y = G xi``, ``xi in [-1, 1]^p``, by the tightest
of interval arithmetic on ``xi^T (G^T H_o G) xi`` (diagonal terms in ``[min(S_ii, 0), max(S_ii, 0)]``,
the others in ``[-|S_ij|, |S_ij|]``), on ``y^T H_o y`` over the piece's bounding box, and the sum over
the eigenvectors ``v_i`` of ``H_o`` of ``l_i (v_i^T y)^2`` with ``v_i^T y`` in the piece's exact extent
along ``v_i`` (the hanging two-link arm's reach sets at 1 s 0.6-0.8x those of interval
arithmetic alone), and added to ``P``. Every ``rebox_every`` steps the pieces' bounding boxes
are cut into leaves and re-boxed per leaf (a piece never grows much past its leaf: the difference
terms grow with the square of its size), and the generators beyond ``order * n`` are boxed
(Girard's reduction): both only enlarge the set. The radius is the farthest corner of the pieces'
bounding boxes from the prediction; once a box leaves the partition's root box (the training states'
bounding box, extended toward the held-out and excursion states and over the data's recorded x0 box,
``root_slack`` x their range past them, by at most ``root_extension`` x that range: no leaf reaches
further) it is infinite.
Floating-point rounding of the set arithmetic is not bounded (relative 1e-15; every residual box is
at least 1e-12 of the size of its terms). Cost per step: O(pairs (piece, leaf met) x n^2 x order):
no vertex lists, no grid, gentle in n.

The margins are chosen on held-out data (the ``calibration`` set passed to ``fit``; never the test):
per leaf, the smallest margin that puts all its held-out residuals inside, raised to the largest of
its neighbours' (``smooth``: the quantile of the neighbours taken), times ``safety``, and at least a
base: ``safety`` x the 90th percentile of the own needs of the leaves with ``reliable`` held-out
pairs or more. The leaves beyond the training states' box (the root extension, cut off from the
outer model leaves) are a population of their own: they neither smooth nor set the margins inside;
each gets at least the largest margin of its model leaf's leaves inside (where it extrapolates that
leaf's model) and the base of the leaves beyond in its band and the nearer bands
(`koopman_uq.tubes.partition.BANDS`: a model extrapolates worse the further it goes, and the pairs
far beyond would set the base near the box); a leaf with its own model also gets ``safety`` x what as
many fresh pairs of the step drawn in it need. Excursions
(``excursion_data``: `certify` passes slow square waves, which drive the system where the data
seldom go) raise every leaf they visit to ``safety`` x what their pairs there need; they set neither
the base nor the neighbours' margins. ``pool="auto"`` fits the leaf models both on
their own leaves and grown by half a leaf (a model leaf's part inside the training box), and keeps
the one whose validated boxes, averaged over the held-out pairs, are smaller; where that is its own
leaf, a model leaf whose validated boxes are smaller grown takes that fit (model, box and margins).

Measured while building it (EDMD seed 0 on the paper's data unless said; 2 shared cores; horizon =
radius <= 1 on the paper's test). "val" = the validation split held out (200 trajectories x 200
steps); "sim" = 1000 fresh trajectories x 700 steps, as `reproduce` and `certify` draw them.

========================================================  =========================================
variant                                                   result
========================================================  =========================================
grid tube (tubes/reach.py), val                           3.39 s, 0 of 19 940 held-out steps violated
one zonotope, never re-boxed, val                         2.48 s (the difference terms take over)
pieces halved while they meet > 4 leaves (<= 16), val     2.51 s, 63 s per prediction
boxes per leaf every step (a subpaving), val              2.64 s (wrapping)
re-boxed every 1 / 5 / 10 / 25 / 50 / 60 / 100 steps      2.47 / 2.66 / 2.95 / 4.54 / 4.5-4.8 / 4.93 / 3.05 s
margins without / with neighbour smoothing, val           28 / 1 of 20 000 held-out steps violated
residual box's smallest half-width 1e-9 / 1% of largest   20 of those 28 violations on the flat axis
leaves of 100 / 50 / 30 pairs, sim                        -  / 4.99 s, 0 of 34 988 / 7.0 s, 2 of 34 988
own leaf / pooled 0.5: largest needed margin              Lorenz 17.2 / 1.16, cart-pole 3.7 / 0.21
own leaf / pooled 0.5: Van der Pol horizon, val           4.47 / 1.97 s (hence ``pool="auto"``)
cut the leaf box's longest side, not the points' spread   Lorenz largest needed margin 17 -> 49: dropped
outer leaves extended 25% beyond the data                 Lorenz +0.08 s: dropped
pieces halved instead of re-boxed (cart-pole, val)        no gain, 3-6x slower: dropped
order 4 / 8 / 16 (cart-pole, val, 3 tests)                0.75-1.52 / 0.81-1.57 / 0.84-1.62 s
margins of leaves with >= 100 held-out pairs unsmoothed   cart-pole (sim) 1.15-2.0 s but 9 of 19 994
                                                          violated; Van der Pol 13 of 34 988: dropped
safety 2, max of neighbours, base over >= 200 pairs, sim  Van der Pol 4.69 s, 0 of 34 988 violated;
                                                          cart-pole 0.55-2.0 s (4 tests)
median of neighbours, pool by the leaves' mean box, sim   Van der Pol 7.0 s, 0 of 34 988; cart-pole
                                                          1.16-2.0 s; Lorenz 0.73-1.24 s (kept)
base at the 99th percentile instead of the 90th          cart-pole 0.12-0.85 s: dropped (its 10
                                                          violations sit in leaves at the base)
re-boxed early above 5000 (piece, leaf) pairs             Lorenz prediction 18 s -> 3.5 s, 0.99 ->
                                                          1.2 s finite (kept)
where the width comes from (Lorenz, affine, CLI flow)     per step the hull of the widened residual
                                                          boxes of the leaves met (0.005-0.025) beats
                                                          the differences f_t - f_r (1e-4-5e-3): a
                                                          larger set meets worse (sparse) leaves
same, residual boxes unwidened / x2 / x4 (as fitted)      1.85-2.0 / 0.62-2.0 / 0.38-0.96 s (5 x0)
leaf models quadratic in x (kept; x_quadratic)            training residual half-width, median over
                                                          leaves: Lorenz 1.7e-5 -> 1.7e-9, two-link
                                                          arm 4.0e-3 -> 2.1e-3. CLI flow, r <= D/4,
                                                          5 x0 each: Lorenz 0.38-0.96 -> 2.0 s,
                                                          cart-pole 0.45-2.0 -> 0.99-2.0 s, Roessler
                                                          2.0 -> 2.0 s (r at 1 s 0.01-0.11 ->
                                                          0.001-0.02), two-link arm 0.07-0.39 ->
                                                          0.06-0.48 s (short of 1 s: its square-wave
                                                          states lie in leaves whose 70 training
                                                          pairs cover a corner; margins up to 93)
models on train + half the calibration, margins on rest   arm 0.22-0.79 s but 103 of 39 952 check
                                                          steps violated, fit 360 s: dropped
per-leaf choice of pool (0, 0.5) x form (affine, quad.)   arm 0.04-0.20 s, base margin 15, 78 of
by the leaf's own validated box                           37 677 violated (selection on the same
                                                          held-out pairs): dropped
ridge leaf models (ridge 0 / 1e-7 / 1e-6 / 1e-5), CLI     unicycle (3 states, user system; leaves'
flow, r <= D/4 on 5 square-wave tests; check steps        pairs on slivers: a held-out pair 34 x the
violated on 200 mix + 100 square-wave trajectories        training pairs' extent away, least-squares
                                                          margins up to 86 000): 0.12-0.44 / 0.43-
                                                          0.86 / 0.45-0.97 / 0.43-0.72 s, 193 / 98 /
                                                          28 / 18 violated; cart-pole, Lorenz, Van
                                                          der Pol unchanged (2.0 s but one cart-pole
                                                          test 1.09 s; 23 / 3 / 5-9 violated): 1e-6
                                                          kept. Two-link arm (4 states, gravity):
                                                          0.01-0.02 s at every ridge; with margins
                                                          0 everywhere (an oracle) 0.12-0.43 s: its
                                                          leaf models, not the margins, limit it
at least 2 / 5 / 7 / 10 training pairs per feature in a   unicycle 0.44-0.6 / 0.56-1.98 / 1.63-2.0 /
leaf (with ridge auto; sweep on the same flow; 7 and 10  same s, 7 / 0 / 0 violated; cart-pole 1.07-
give the same leaves: median splits halve the counts)     2.0 / 1.03-2.0 / 1.02-2.0 s, 18 / 0 / 0;
                                                          Lorenz 2.0 s, 3 / 1 / 1; Van der Pol 2.0 s,
                                                          2 / 2 / 2 (paper test through the CLI at 7:
                                                          7.0 s, inside at 701 of 701 steps); arm
                                                          0.01-0.02 s: 7 kept
margins of leaves with >= `reliable` held-out pairs       unicycle 0.5-2.0 s (2 of 5 tests >= 1 s
without the base (floor 0.05 / safety x the median of     more) but check violations x2-3 (44 of
the judged leaves' needs)                                 39 328; cart-pole 24, Lorenz 16): dropped
horizontal two-link arm (CLI flow, 5 tests; check         before: 0.03-0.33 s, 0 / 0 violated.
violations on 200 mix / 100 square-wave trajectories)     Leaf residuals with x_i x_j u_k (in-leaf
                                                          max, 4 leaves): 7-20x smaller. Margins set
                                                          to the tests' own needs (an oracle): 1.0-
                                                          2.0 s, so the models suffice; the fitted
                                                          margins are 15-180 where the tests need
                                                          <= 4: the held-out pairs far (> 5% of
                                                          the range) from any training state need
                                                          up to 19, near ones <= 3.7
xu_quadratic                                              0.03-0.29 s, 0 / 0
margins widened alike on every axis (a_i + 2 m max a),    picked by the box score, 0.04-0.14 s:
chosen against (1 + 2 m) a_i by the box score             dropped
xu_quadratic, refine_held 300 / 1000                      0.05-0.39 s, 4 / 0 / 0.15-0.44 s, 0 / 0
xu_quadratic, model_share 0.5 (without / with refine     0.14-0.25 s, 2 / 0 / 0.43-0.61 s, 1 / 0
1000)                                                     (certify 188 s / 183 s)
xu_quadratic + refine_held 1000 on the other systems      unicycle 2.0 s on all 5 (default: 1.63-
of the flow                                               2.0), 0 / 0; CSTR 2.0 s, 11 / 0; coupled
                                                          Duffing 2.0 s, 24 / 35 (default 0 / 14):
                                                          more check violations, and not run on the
                                                          reproduction: options, not the default
margins per axis of the leaf's frame (axis_margins;      default 0.05-0.35 s, 6 / 0; xu_quadratic
horizontal arm: the large needs sit on the velocity       0.31-0.65 s, 0 / 0; + refine_held 1000
axes, the position axes need 0 but were widened alike)    0.36-0.94 s, 0 / 0 (the best so far; tests
                                                          1-3 end where the set leaves the data's
                                                          box). Alone on the other systems: the
                                                          same horizons (unicycle 1.65-2.0 s), check
                                                          violations CSTR 10 / 0 (default 8 / 0),
                                                          Roessler 17 / 27 (same), drone 0 / 52 (0 /
                                                          76), coupled Duffing 16 / 30 (0 / 14); Van
                                                          der Pol (CLI flow, paper test) 7.0 s, 4 of
                                                          139 957 fresh steps (default 1): option
the same with refine_held 1000 and xu_quadratic on the   all 2.0 s as the default (unicycle 2.0 s
other systems                                             on all 5), violations unicycle 9 / 3, CSTR
                                                          11 / 0, Roessler 1 / 23, drone 0 / 60,
                                                          Duffing 39 / 35; gravity arm 0.01-0.03 s:
                                                          not the default
margins by distance bands: a state within d_b (max-norm,  horizontal arm (axis, xu, refine 1000):
normalised) of a training state gets margins validated    0.39-0.98 s against 0.36-0.94 s, 10 / 1
on the held-out pairs within d_b (0.02 / 0.04 / 0.08)     violated (0 / 0): the reach set's width
                                                          passes the bands within ~10 steps, and
                                                          nearby held-out pairs understate the
                                                          tails: built, measured, removed
one global quadratic model, residual boxes per leaf       global x, u quadratic fit on the arm:
                                                          held-out residual up to 0.10 per step on
                                                          w2, above the local leaves': not built
safety 3 (instead of 2), all systems of the flow          violations CSTR 4 / 0, Roessler 7 / 20,
                                                          drone 0 / 57, Duffing 0 / 0, but unicycle
                                                          1.04-2.0 s, drone one test 0.44 s, Duffing
                                                          one 1.7 s; the misses are 1.0-2.4x the
                                                          box (unseen parts of a leaf), not a small
                                                          shortfall: kept 2
horizontal arm, axis + xu + refine 1000 (0.36-0.94 s):    smooth 0: the same; a base per judged leaf
what else bounds it                                       from its judged neighbours (q90): 0.37-
                                                          0.96 s; no base for judged leaves: 0.40-
                                                          1.25 s, 5 / 0; safety 1: 0.43-1.51 s,
                                                          25 / 0 violated (tests 1 and 3 stay at
                                                          0.40-0.44 s in all). The leaf of a test's
                                                          x0 needs 0.28 on its own (1018 held-out
                                                          pairs) and gets 10.6 (the base: 2 x the
                                                          judged leaves' 90th percentile), and its
                                                          judged
                                                          neighbours' percentile is about the same;
                                                          the reach set, 0.4 wide in w2 after
                                                          0.15 s, meets the leaves that need it
must-hold flow on 50 square-wave tests per system (x0    tests with r <= D/4 for >= 1 s (the tube
uniform in the x0 box, seed 9; r <= D/4, the tube         ended at a failed check along the truth),
withdrawn at a failed check), root box: the training      training box / + 10% / + 25%: drone 42 /
box / extended toward the held-out states by at most      47 / 47, ball and beam 43 / 50 / 50,
10% / 25% of its range (root_extension)                   unicycle 45 / 50 / 46, coupled Duffing
                                                          49 / 49 / 49, Roessler 49 / 48 / 48, CSTR
                                                          50 / 50 / 50, horizontal arm 0 / 0 / 0;
                                                          cart-pole (built-in, the same flow) 33 ->
                                                          41 at 10% (median 1.08 -> 1.39 s).
                                                          The misses at the training box were the
                                                          reach set leaving it (drone 8 of 8,
                                                          unicycle 5 of 5, ball and beam 7 of 7,
                                                          whose truth itself leaves it in 7 tests).
                                                          Fresh check violations (200 mix / 100
                                                          square) at 10%: unicycle 37 / 0 (0 / 0;
                                                          all in the extension, 1.04-1.17x the
                                                          box), CSTR 11 / 0 (8 / 0), Roessler 6 / 8
                                                          (17 / 27), drone 0 / 57 (0 / 76), Duffing
                                                          0 / 14 (same), ball and beam 0 / 0; Van
                                                          der Pol (CLI flow) 7.0 s, 0 of 139 989
                                                          fresh steps: 10% kept (root_extension)
whole root over the held-out states (no cap)              ball and beam 0 of 50 (its held-out states
                                                          reach far: the outer leaves' fits and
                                                          margins degrade), horizontal arm 0.35-
                                                          0.64 s on the 5 tests: capped instead
margins validated on simulate's square wave too (1000     violations drop (drone 76 -> 9, Roessler
more calibration trajectories)                            44 -> 14, Duffing 14 -> 0, CSTR 8 -> 2)
                                                          but 50-test passes drone 42 -> 42, Duffing
                                                          49 -> 47, Roessler 49 -> 50; one 5-test
                                                          drone test 2.0 -> 0.45 s: not kept
order 8 / 12 / 16 / 24 / 32 (the same 50 tests per       cart-pole 41 / 43 / 45 / 46 / 46 of 50
system; their misses at 8 were 0.83-0.99 s, the set      (median 1.39 / 1.44 / 1.49 / 1.51 /
wrapped by the reduction's boxes)                         1.52 s), predict median 0.43 / 0.29 /
                                                          0.40 / 0.42 / 0.49 s; drone, ball and
                                                          beam, unicycle, Duffing, Roessler, CSTR,
                                                          arm, Lorenz (30 tests), quadrotor (20):
                                                          the same counts at 8 / 16 / 24; Van der
                                                          Pol 7.01 s at all: 16 kept
the extension's parts beyond the training box cut off   50 tests, r <= D/4 for >= 1 s, from / to
as leaves of their own (their margins: at least their    (order 16): cart-pole 45 / 49, drone 47 /
model leaf's largest and the base of the leaves beyond;  49, ball and beam, unicycle, CSTR 50 / 50,
the needs beyond neither smooth nor set the margins      Duffing 49 / 49, Roessler 48 / 48, Lorenz
inside, nor the pool score). Why: a drone test from      49 / 49, arm 0 / 0 (median 0.09 / 0.13 s),
vz = -0.97 grew 0.014 per step on vz, its outer leaf's   quadrotor 20 / 20; r at 1 s (median)
margin (4.4, the largest) set by held-out pairs beyond   cart-pole 1.2 / 0.74, ball and beam 0.62 /
the data, where its model extrapolates; after the cut   0.46, unicycle 0.34 / 0.17, quadrotor
its path's leaves have 0.05-0.09, 0.002 per step         0.14 / 0.09, the rest the same; fresh
                                                          check violations (200 mix / 100 square)
                                                          unicycle 37 / 0 -> 6 / 0, Lorenz 10 / 0 ->
                                                          2 / 0, cart-pole 0 / 0 -> 0 / 1, the rest
                                                          the same; Van der Pol 7.01 s, 0 of 139 989
                                                          fresh steps (kept). Cut into 2^k parts
                                                          per leaf: quadrotor 9802 leaves, predict
                                                          2.9 s (k + 1: 1593, 0.4-0.9 s); without
                                                          the base beyond: unicycle 86 / 0; pool
                                                          scored over all leaves: Duffing 48 and
                                                          Lorenz base 88 (the thin leaves beyond
                                                          outweigh those inside)
reduction boxing in the principal frame of the boxed      cart-pole 10 / 18 of 50 (Girard 41):
generators (chosen by norm / by Girard's score)           dropped
residual boxes also over 5-fold cross-validated           horizontal arm (xu_quadratic) base margin
residuals (folds by trajectory: the leaf models'          51 -> 21 but widened boxes only 0.047 ->
in-sample residuals understate held-out ones)             0.040 (median); cart-pole 41 -> 40 of
                                                          50: dropped (the held-out pairs lie where
                                                          no training trajectory went, not merely
                                                          outside the fit)
horizontal arm, 5 CLI-flow tests: what fills the gaps     the held-out pairs > 8% of the range
between training trajectories (xu_quadratic; the leaf     (max-norm) from any training state need
models on the training pairs + half the calibration       4-30x a leaf's training box, those within
trajectories, unthinned, 700 steps; margins on the        1% need 1.1-2.9x: the tests' own residuals
other half)                                               are 0.0001 per step, the boxes 0.03. With
                                                          the share: pool 0, ridge 0: 0.55-1.19 s
                                                          (3 of 5 >= 1 s; base margin 5.7, fit
                                                          20 s); pool and ridge auto: 0.34-1.07 s
                                                          (fit 211 s); thinned to the training
                                                          count (model_share as it is): 0.09-
                                                          0.91 s; without xu_quadratic 0.26-0.44 s;
                                                          the share's first 200 steps only 0.15-
                                                          0.47 s; gravity arm 0.10-0.14 s (default
                                                          0.01-0.02): not kept, the gravity arm
                                                          stays far from 1 s and the other systems
                                                          were not rerun
the same share, only pairs inside the training box      50 tests, >= 1 s (default): horizontal arm
(the giant leaves of the 700-step calibration states     35 (0), cart-pole 49 (49), drone 47 (49),
gone), with xu_quadratic, axis_margins, refine_held      ball and beam 50 (50), unicycle 39 (50),
1000, pool 0, ridge 0 (fit 10-19 s): the horizontal     Duffing 49 (49), Roessler 45 (48), CSTR 46
arm's 5 CLI-flow tests 0.97-1.80 s (4 of 5 >= 1 s)       (50), Lorenz 34 (49), gravity arm 0 (0,
                                                          median 0.21 s); but
                                                          fresh check violations (200 mix / 100
                                                          square) arm 47 / 4 (0 / 0), cart-pole 47 /
                                                          39 (0 / 1), Lorenz 137 / 73 (2 / 0), CSTR
                                                          50 / 35 (11 / 0), Roessler 30 / 16 (7 /
                                                          8), drone 46 / 58 (0 / 57): the base sinks
                                                          to the floor (0.05), the leaves are 2-3x
                                                          as many and their boxes tight, and fresh
                                                          residuals exceed them by 1.05-3.4x in
                                                          leaves with 500-800 held-out pairs
                                                          (min_margin 0.5: cart-pole and CSTR the
                                                          same, Lorenz 99 / 54): not kept
why the arm's margins: held-out needs by input family     horizontal arm, leaf models on the training
(needed widening of the leaf's training residual box,     pairs + 1000 i.i.d. ones of 700 steps:
per held-out pair, 1 = inside)                           i.i.d. pairs q90 / q99 0.54 / 1.1 (1% > 1),
                                                          square-wave pairs 4.3 / 14 (40% > 1): the
                                                          leaf models miss where square waves drive
                                                          the arm, and the data (i.i.d.) never go
leaf models on the training pairs + simulated ones:      20 square-wave tests per system (seed 9),
4000 trajectories x 200 steps under the square-wave /    >= 1 s (50-test default above): horizontal
i.i.d. mix, their pairs inside the training box (tube_    arm 13 (0; median 1.33 s), gravity arm 0
data; `certify` draws them where it simulates), with     (0; 0.21 s), cart-pole 19, drone, ball and
xu_quadratic and axis_margins                            beam, unicycle, Duffing, CSTR, Lorenz 20,
                                                          Roessler 19; r at 1 s (median) cart-pole
                                                          0.12 (0.74), drone 0.012 (0.09), ball and
                                                          beam 0.17 (0.46), unicycle 0.07 (0.17);
                                                          fresh check violations (200 mix / 100
                                                          square) arm 1 / 0 (0 / 0), cart-pole 1 / 4
                                                          (0 / 1), drone 11 / 2 (0 / 57), ball and
                                                          beam 0 / 0, unicycle 19 / 0 (6 / 0),
                                                          Duffing 3 / 10 (0 / 14), Roessler 9 / 2
                                                          (7 / 8), CSTR 0 / 0 (11 / 0), Lorenz 4 / 1
                                                          (2 / 0), gravity arm 16 / 9; fit 37-180 s.
                                                          Kept: the "auto" options (on with tube
                                                          data). The same without xu_quadratic and
                                                          axis_margins: arm 3 of 20, 32 / 0; with
                                                          all the simulated pairs (the root grows):
                                                          8 of 20, 12 / 0; 1000 i.i.d. trajectories
                                                          of 700 steps in place of the mix: 1-3 of
                                                          20. Through the CLI (benchmarks/unseen_
                                                          flow.py, 5 tests, fresh checks 200 mix /
                                                          100 square; before in brackets):
                                                          horizontal arm 1.0-2.0 s (0.10-0.17),
                                                          0 / 0 (0 / 0); gravity arm 0.03-0.26 s
                                                          (0.01-0.02); drone, unicycle, motor
                                                          pendulum, quadruple tank (1.65-2.0),
                                                          bicycle, elastic joint, food chain 2.0 s
                                                          on every test; violations drone 20 / 37,
                                                          unicycle 28 / 24, motor pendulum 23 / 1
                                                          (2 / 0), quadruple tank 51 / 0 (0 / 0),
                                                          bicycle 1 / 0 (4 / 0), elastic joint 0 /
                                                          3 (0 / 0), food chain 3 / 6 (26 / 6);
                                                          certify 80-273 s at load 2-3.4 (41-162 s)
a leaf model fit on at most 100 pairs per feature        quadrotor fit with tube data 644 -> 145 s
(evenly thinned; its residual box on all of them)        (pool 0.5 grows a 6-state leaf ~64x), the
                                                          horizontal arm's CLI flow the same (1.0-
                                                          2.0 s, 0 / 0), certify 183 -> 117 s
acrobot (added to the CLI flow after the defaults, run    r <= D/4 for 0.29-0.69 s on the 5 tests:
once): what bounds it (per step, the largest piece)      the set leaves the data's box first. Up to
                                                          ~0.4 s its width grows by the widened
                                                          boxes of the leaves it meets (0.007-0.034
                                                          per step: the training box x 5.2, the
                                                          per-axis base margin 2.1 binding on every
                                                          leaf of the tests), then it meets sparse
                                                          outer leaves (boxes 0.2-0.7, margins ~10)
                                                          and grows ~0.5 per step. Margins x 0.5 /
                                                          0.25 / 0 (oracles, unvalidated): 0.34-
                                                          0.82 / 0.53-1.01 / 0.59-1.40 s
acrobot: residual boxes over the leaves' exact leave-     boxes 1.44x the in-sample ones (median
one-out residuals (hat matrix), margins validated as     leaf), widened boxes after the margins
before                                                    0.021 -> 0.020 (median), r <= D/4 0.26-
                                                          0.61 s (0.29-0.69), fresh violations 5 / 3
                                                          (17 / 8): no tighter, not kept
what no partition beats (benchmarks/local_fit_floor.py:   acrobot 0.002 (0.0004-0.013), gravity arm
the leaf model fit on the 600 pairs nearest each test     0.017 (0.0014-0.62), horizontal arm
state, its largest residual there; the EDMD error's       0.00033; EDMD above D/4 within 1 s on
own passes above D/4 within 1 s on 50 square-wave        12 / 3 / 0 of 50 tests (no
tests; a perturbation of x0 stretched in 1 s)            sound radius about it can stay below);
                                                          stretch 7.4 / 6 / 1.2 x. Mass
                                                          chain, epidemic, quadruple tank: 3e-8,
                                                          5e-8, 1.4e-6 per step, 0 of 50
one-step pairs of the simulator joined to the fit and    gravity arm (5 CLI-flow tests, r <= D/4):
the margins' pairs: (x, u) uniform in the training box   0.14-0.30 s uniform, 0.06-0.32 s short
(400 000 / 200 000), or 40 000 / 20 000 trajectories of  (0.03-0.26 s as fitted); quadruple tank,
10 steps from the x0 box (the tests' start is visited    short: square-wave tests (200) with a
by one step of every trajectory only)                     failed check 3 -> 6: not kept
residual boxes at least 1e-12 of the size of the         mass chain (linear: the leaf models fit
residual's terms (|x_next| + max|F| |theta|; rounding   exactly, boxes ~2e-16): square-wave tests
is ~n_feat x 1e-16 of it)                                 (200) with a violation 7 -> 0, r at 1 s
                                                          2e-13 -> 1e-9; two of the CLI flow's 5
                                                          tests had been withdrawn at 1.19 and
                                                          1.77 s by rounding (kept)
the root over the data's recorded x0 box too (within     square-wave tests (200, x0 uniform in the
the same 10% cap): a start beyond every training and      box) with a failed check: Bergman 2 -> 1,
held-out state was unchecked at step 0, its tube gone     quadruple tank 3 -> 2, reactor in kelvin
                                                          1 -> 0 (each: one start outside) (kept)
a third of the tube data under simulate's square wave    square-wave tests (200) with a failed
(`--signal square`, the README's test signal), and      check: Moore-Greitzer 5 -> 2, quadruple
1000 such trajectories more to validate the margins     tank 2 -> 1, drone 2 -> 0, but coupled
                                                          Duffing 2 -> 5; horizons the same (2.0 s);
                                                          gravity arm (all of them added) 0.04-0.24
                                                          s: mixed, and tuned to one signal: not
                                                          kept
root extension 25% instead of 10% (horizontal arm, 50   34 of 50 tests >= 1 s either way (median
fresh square-wave tests: 8 of 200 truths leave the      1.27 -> 1.47 s): not what bounds it
data box by 10-20% of its range within 1 s)
smallest margin (min_margin) 0.25 instead of 0.05 (the   square-wave tests (200 per system, seed 9)
base of well-fit systems sat at it: a leaf box x 1.1;    with a failed check before 1 s, 21 systems
the misses there needed 1.07-1.34x, of leaves with       of the CLI flow: 38 -> 28 (motor pendulum
100-250 training pairs)                                   6 -> 0, reactor 2 -> 0, reactor in kelvin
                                                          2 -> 0, unicycle 1 -> 0, Bergman 1 -> 0;
                                                          the rest in leaves with margins 1.7-5.7, the
                                                          same); r <= D/4 on 30 of them: the same
                                                          times on every system (613 of 630 >= 1 s,
                                                          612 before) (kept)
residual boxes at least eps x the training states' range  square-wave tests (200) with a failed
along each frame axis (|diag(range) q|): the misses of    check before 1 s at eps 0 / 1e-8 / 1e-7 /
the flow sat in boxes of 1e-10-1e-4 (Roessler's ~5e-10:   1e-6 / 1e-5: Roessler 3 / 9 / 3 / 0 / 0,
a quadratic vector field fit almost exactly), exceeded    Moore-Greitzer 3 / 2 / 2 / 3 / 5 (r <= D/4
1.01-1.8x                                                 >= 1 s on 30: 29 / 29 / 29 / 27 / 20),
                                                          drone 2 / - / - / 3 / 0, coupled Duffing
                                                          4 / - / - / 4 / 9, quadruple tank 4 / - /
                                                          - / 2 / 2, food chain 1 / - / - / 0 / 0:
                                                          the floor moves the needs the margins are
                                                          validated on, so misses move too, and
                                                          expanding systems (the compressor) pay
                                                          for its width: not kept
horizontal arm at the 0.25 smallest margin: what ends     its 30 fresh tests' tubes end where a
the tests short of 1 s (base margin 0.25; smooth 0.25,    piece's box leaves the root box, at r
reliable 100, min_held 40: the same 19 of 30)             0.2-1.2 (D/4 = 1.79) with the truth
                                                          0.1-0.65 inside it. Not built: clipping
                                                          the set to the root (an assumption that
                                                          the truth stays in the data's box) would
                                                          make the radius of a system that leaves
                                                          the data finite, and say nothing
the reach set cut to the root box where it leaves it      horizontal arm (30 tests) 19 -> 22 of 30
(the truth's staying in the root then assumed, and        >= 1 s (median 1.23 -> 1.40 s), but 0.66
checked)                                                  -> 11 s of propagation per test (the cut
                                                          sets meet many more leaves); acrobot 1 ->
                                                          1 of 30: not built
the slow square waves of certify's fourth family          tests (200) with a failed check before 1
(half of it) raising the margins of the leaves they       s under Korda's wave / a 1 s-period wave:
visit only (not the base, not the neighbours); root      quadruple tank 4 / 27 -> 2 / 18, drone 2
10%                                                       / 31 -> 2 / 29, unicycle 0 / 22 -> 0 /
                                                          22; horizontal arm 19 of 30 >= 1 s either
                                                          way. What is left under the slow wave is
                                                          mostly the truth leaving the root (the
                                                          unicycle's 22: its states 10-25% of the
                                                          range beyond the training box within 1 s)
the same, the root reaching up to 25% toward them and     unicycle 0 / 22 -> 0 / 2, quadruple tank
the held-out states                                       4 / 27 -> 0 / 4, drone 2 / 31 -> 2 / 5;
                                                          horizontal arm 19 -> 17 of 30 >= 1 s
                                                          (median 1.23 -> 1.08 s)
model leaves fit on their part inside the training box    horizontal arm, 50 tests >= 1 s (median):
(grown by the pool; before, the extension's leaves        root 10% 34 (1.27 s, as before), 25% 36
widened the outer ones' fit regions), and then: the      (1.47 s); with the excursions' states in
root at 10% / 25% / 25% toward the excursions too / and   the root 31, raising the margins too 30
the excursions raising the margins                        (1.08 s). Moore-Greitzer 49 / 49 / 47 /
                                                          47; drone (the last two) 48 / 48, 49
                                                          before. Kept: the
                                                          last (``excursion_data``, root_extension
                                                          "auto"), for the slow waves; through
                                                          certify, 50 tests on each of 21 systems
                                                          (benchmarks/must_hold_tests.py): under
                                                          Korda's wave 1021 pass (1026 with the
                                                          slow family calibrating alone), under a
                                                          1 s-period wave 977 (unicycle 45 -> 50,
                                                          quadruple tank 42 -> 49, drone 43 -> 47,
                                                          reactor 49 -> 50)
the tube data with slow square waves too (half as many    sound part of the Must-hold, 50 tests
as the mix, periods 0.8-2.4 s, the data's length:        (r <= D/4 for 1 s, truth inside, check),
`certify`'s `simulated_tube_data`): the leaf models      Korda's / 1 s-period wave: rotor
fit where a wave held at a corner drives the state       oscillator 27 -> 46 / 24 -> 39, Moore-
                                                          Greitzer 47 -> 49, drone 48 -> 50 / 47 ->
                                                          49, unicycle 50 / 50, quadruple tank 49 ->
                                                          48 (1 s), horizontal arm 30 -> 29 (kept;
                                                          through certify: benchmarks/
                                                          must_hold_tests.py)
what bounds the rotor oscillator and the horizontal      in memory, unsound: the leaves beyond the
arm (their margins set to the base, in memory)           training box at the base 43 / 47 of 50
                                                          (27 / 30 as fitted), the leaves inside at
                                                          the base 47 / 42, all 50 / 50. The arm's
                                                          truths go beyond the box (its leaves
                                                          there add 10-60x an inner leaf's box per
                                                          step)
and the leaves beyond the box fit on the tube data's      rotor oscillator 46 -> 41, horizontal arm
pairs beyond it in their own grown region (where it      29 -> 29: not kept
holds enough; their own margins)
and the partition grown from all the tube data's pairs    rotor oscillator 46 -> 18, horizontal arm
(beyond the box too)                                      29 -> 20, fit 113-167 s: not kept
what the slow waves cost Bergman under a 1 s-period      its leaves at the insulin's equilibrium (a
wave (49 -> 41 of 50 through certify; the reach sets     held input of 0) are fit on pairs of that
leave the root at 0.34-0.97 s)                           one input: the held-out pairs there need
                                                          their boxes widened up to 2e9x (0.2x
                                                          before), widening them to 1.3 per step
the partition split on the slow waves' pairs thinned     Bergman (1 s wave) 41 -> 39 of 50, largest
to one per cell of a 100^(n+m) grid (the models fit on   leaf margin 1.9e9 -> 1.4e7: not kept
all of them)
a quarter as many slow waves as the mix (0.5 kept)       Bergman (1 s wave) 41 -> 49, rotor
                                                          oscillator 46 -> 39: not switched (one
                                                          system each way; the rest not rerun)
the partition split on the training and mix pairs only   Bergman (1 s wave) 41 -> 43 (largest leaf
(the slow waves' pairs join the leaf fits alone)          margin 0.72), rotor oscillator 46 -> 41:
                                                          not kept
what ends a cart with an upright pendulum at once (0 of  its leaves near upright reach over 10 rad
50 tests, r <= D/4 for 0.02-0.29 s; the pendulum falls   of the angle (a median cut would leave a
and spins in the data)                                    side under min_train), their pairs at one
                                                          end: fit over the whole leaf grown by the
                                                          pool, their residual boxes are 0.2-0.4 per
                                                          step (the data's largest step 0.26).
                                                          Tried: a model leaf's empty part (over
                                                          half its width on one side) cut off as a
                                                          leaf sharing its model, as the root
                                                          extension's are: the cart-pole's median
                                                          0.12 -> 0.17 s, still 0 of 50; the
                                                          hanging arm the same (0, 0.28 s): not
                                                          kept. Both move fast where their data
                                                          are sparse; what would serve them is data
                                                          there, not a finer cut
what ends the rotary pendulum and ball and beam under     the truth leaving the root: every one of
a 1 s-period wave (39 and 44 of 50)                       their 17 failed checks is a state beyond
                                                          the training box by the 25% cap, 0.31-
                                                          0.58 s into a wave held at a corner
the root at 50% toward the excursions (as the tree       rotary pendulum 1 s 39 -> 50, ball and
was built: widths relative to the root, the held-out     beam 44 -> 50, but the rotor oscillator
states in the extension counting toward min_held)        46 -> 33 / 39 -> 30: its leaves inside
                                                          the training box changed (median margin
                                                          0.97 -> 1.67), not kept
the tree inside the training box independent of the      simulate's / 1 s wave, 50 tests: root
extension (widths relative to the training range, only  25% / 50% / 100%: rotor oscillator 44 / 39,
held-out states inside it counting there), the root at   43 / 38, 43 / 38; rotary pendulum 50 / 39,
25% / 50% / 100% toward the excursions                    50 / 50, -; ball and beam 50 / 44, 50 /
                                                          50, -; Bergman 49 / 43, 49 / 43, 49 / 43;
                                                          at 50%: horizontal arm 29 / 12 -> 30 /
                                                          17, drone 50 / 49 (as before). Kept: 50%
                                                          (root_extension "auto"); with the bands
                                                          below, through certify on the 25 non-
                                                          chaotic systems (must_hold_tests.py):
                                                          1220 -> 1220 / 1155 -> 1180 of 1250
and the extension's leaves cut in bands (at 25% of the   horizontal arm 30 / 17 -> 32 / 20 (its
range from the box: partition.BANDS; a leaf beyond       truths go beyond the box), rotor
taking the margin of its model leaf's leaves inside      oscillator 43 / 38 -> 44 / 38, the other
only): the flexible joint had fallen 50 -> 46 (1 s)      20 of 22 the same (kept). The flexible
                                                          joint's 4 are not the extension's: its
                                                          leaves inside changed with the
                                                          partition, and pool="auto" now picks 0
                                                          (mean validated box 7.3e-4 but the
                                                          largest 0.43; 0.5 before, the largest
                                                          0.009). Moore-Greitzer's 4: two failed
                                                          checks in leaves inside, two reach sets
                                                          leaving the root on a side no held-out
                                                          state reaches (the row after next)
pool 0.5 instead of "auto" (flexible joint, rotor         flexible joint 50 / 46 -> 49 / 50, rotor
oscillator)                                               oscillator 44 / 38 -> 44 / 38: not
                                                          switched (one system, one test net)
the root at least 10% beyond the training box on every   Bergman (1 s wave, sound part) 43 -> 44,
side, where no held-out state goes too (in memory)       Moore-Greitzer 46 -> 47: the reach set
                                                          leaves the root on a side the truth never
                                                          nears; not kept (a test each, leaves no
                                                          held-out pair validates)
the base per band beyond the box (partition.BANDS: 5%,    through certify (unseen_flow.py), the
25% and 50% of the range from it; a band at least the     same data, models and tests, 25 / 25 / 20
nearer bands' base; one base over every leaf beyond       tests under simulate's / 1 s / 2 s wave
before) and the root at 100% toward the excursions        (must_hold_tests.py), on the 22 systems
(50% before)                                              that fail any: 532 / 511 / 333 ->
                                                          540 / 512 / 349; rotary pendulum 2 s 7 ->
                                                          20 (its failed checks all the truth
                                                          leaving the 50% root), ball and beam 2 s
                                                          18 -> 20, rotor oscillator 21 / 19 / 12
                                                          -> 25 / 21 / 13, horizontal arm 14 / 8 /
                                                          5 -> 18 / 9 / 5 (its radius passes D/4
                                                          first), drone 1 s -1 / 2 s +1, unicycle
                                                          1 s -1, Lotka 2 s -1, 15 others the same
                                                          (four more fail none now, the hanging arm
                                                          all, as before). reproduce: 8 of 8 models
                                                          7.00 s, 0 of 35000 check violations, as
                                                          before; certify of the horizontal arm 68
                                                          -> 78 s (quiet). Kept. The 2 s wave's
                                                          failures left: 44 failed checks (before,
                                                          mostly in leaves beyond, residuals just
                                                          past their validated margin), 23 radii
                                                          above D/4, 19 calibrated shares (of 500)
each model leaf its own (pool, ridge): of the four        in memory, 25 tests under simulate's / a
fits, the one whose validated boxes are smallest          1 s wave (sound part): horizontal arm 18 /
on its leaves (inside the training box); or that          9 -> 23 / 13, but Lorenz-96 25 / 23 -> 22
only where it is over 2x / 4x smaller than the            / 16, DC motor 25 / 25 -> 23 / 17, the
global choice's                                           drone 25 -> 24, fresh check failures (200
                                                          mix trajectories) reactor 0 -> 11, CSTR in
                                                          kelvin 0 -> 8, Bergman 3 -> 10; 4x: the
                                                          arm 22 / 11, Lorenz-96 23 / 20, reactor
                                                          0 -> 8: choosing per leaf on the held-out
                                                          pairs that validate it overfits them; not
                                                          kept (the upright cart-pole 0 of 25
                                                          either way: its leaf near upright spans 5
                                                          rad of the angle at either pool)
a model leaf at the larger pool (0.5) where its           in memory, the 13 of 26 systems whose pool
validated boxes are smaller with it than with the         is 0 (the rest cannot change), 25 tests
pool chosen for all (0), its model, residual box          under simulate's / a 1 s wave (sound
and margins as fitted with that pool; never the           part): horizontal arm 18 / 9 -> 23 / 13,
smaller pool (the row before)                             Moore-Greitzer 23 / 23 -> 23 / 24,
                                                          flexible joint 25 / 23 -> 25 / 24, rotor
                                                          oscillator 25 / 21 -> 25 / 22, nine the
                                                          same (the hanging arm 0, median 0.29 ->
                                                          0.34 s); fresh check failures on 200 mix
                                                          trajectories the same (the arm 16 / 16,
                                                          chemostat 51 / 51, coupled Duffing 13 /
                                                          13). Through certify, 25 / 25 / 20 tests
                                                          under simulate's / 1 s / 2 s wave: the arm
                                                          18 / 9 / 5 -> 23 / 13 / 7, the four that
                                                          changed 91 / 76 / 54 -> 96 / 83 / 57,
                                                          unseen_flow.py's fresh checks the same.
                                                          Kept. reproduce: 8 of 8 models 7.00 s,
                                                          0 of 35 000 check violations, as before
                                                          (least horizon over the 5 tests: EDMD
                                                          4.40 -> 4.43 s, AE n1=60 4.43 -> 4.61 s)
the neighbours' smoothing by the partition's tree         the same margins to the bit; certify of a
(`KDPartition.touching`, one sort for all leaves)         4-state ball and beam 112 -> 76 s, peak
instead of an (L, L, n) overlap test and a                memory 2.64 -> 1.62 GB (11 652 leaves;
nanquantile per axis; the leaves' maps at each            benchmarks/margin_smoothing.py: 134x,
step only for the leaves the pieces meet                  72x less memory); predict 3.7 -> 2.3 s
                                                          (the horizontal arm; with conformal's
                                                          filter without scipy.signal), the same
                                                          radii
pairs of the system's own step (`certify`'s simulator,    in memory, 10 tests under simulate's / a
`true_step`) from states uniform in every leaf of a       1 s / a 2 s wave (sound part): on 12
first partition of the training pairs, min_train per      systems 319 -> 321 of 360 (horizontal arm
leaf, half of their inputs at the input box's corners     8 / 4 / 3 -> 7 / 7 / 5, its fresh check
(where square waves hold them), the rest uniform in it;   failures 16 -> 0; Bergman, flexible joint
the partition, leaf models and residual boxes made on     +2; quadruple tank, rotor oscillator +1;
them too (the margins still on the held-out pairs alone)  Moore-Greitzer 10 / 10 / 10 -> 9 / 9 / 9,
                                                          ball and beam -2, drone -2, unicycle -1;
                                                          rotary pendulum, chemostat, Roessler the
                                                          same). With every input uniform instead
                                                          (18 more systems, not rerun with the
                                                          corners): the epidemic +5, crane +5 (of
                                                          45), tank in cm, neuron, masses with
                                                          friction +2, Lorenz-96, bicycle -1, 11
                                                          the same; but the rotary pendulum 30 ->
                                                          25 (failed checks after the 2 s wave's
                                                          switch) and Roessler -2, which the
                                                          corners undo. Only in leaves over 4x the
                                                          median volume: less gain (Van de Vusse 7
                                                          / 0 / 10 of 10), more loss (Moore-
                                                          Greitzer 8 / 8 / 7). Through certify, 25
                                                          tests each: the Van de Vusse reactor
                                                          (new; its leaves at the data's sparse
                                                          edge span half the temperature range,
                                                          their boxes 35x their neighbours') 1 / 0
                                                          / 8 -> 23 / 22 / 22, the crane 23 / 2 / 0
                                                          -> 25 / 4 / 2, the rotary pendulum 25 /
                                                          25 / 25 (2 s wave 20 of 20 before),
                                                          Lorenz-96 25 / 23 / 9 (of 20) -> 22 / 24
                                                          / 12, its fresh check failures 2 / 0 ->
                                                          12 / 11. Kept. Cost: the fit 1.5-2x
                                                          (20-56 s -> 38-110 s at load 1-2), leaves
                                                          1.4-1.9x, certify of the 4-state, 2-input
                                                          hanging arm 162 -> 231 s (load 1.3;
                                                          reach-kd 140 s of it). Half as many
                                                          samples: 165 s, but the reactor 3 / 0 / 4
                                                          of 10 (8 / 7 / 7 with min_train): the
                                                          gain needs a leaf to split
every leaf beyond the training box its own model          in memory, 10 tests under simulate's / a
(least squares on min_train pairs of the system's         1 s / a 2 s wave (sound part), 21 systems:
step uniform in it, its box on them; margins at least     185 / 162 / 142 -> 199 / 192 / 175 of 210,
safety x what as many fresh pairs need), a leaf whose     none worse; the aircraft 6 / 0 / 0 -> 10 /
box is over 2x the median of theirs halved across its     10 / 2 (its 2 s-wave truths leave the root,
widest side, up to 3 rounds (`beyond_models`): a          100% of the range beyond), the crane 10 /
model leaf's model extrapolated there misses its own      2 / 0 -> 10 / 10 / 10, the horizontal arm
box (a third of the aircraft's leaves beyond: 10-40x      7 / 7 / 5 -> 10 / 10 / 10, the hanging arm
larger residuals than a fit there); and one leaf          0 / 0 / 0 -> 6 / 2 / 5, TORA 10 / 9 / 5 ->
beyond can span the training range                        10 / 10 / 9, quadruple tank 2 s 5 -> 9;
                                                          fresh check failures (200 mix trajectories)
                                                          111 -> 61 (unicycle 23 -> 0, TORA 20 -> 3).
                                                          Without the fresh pairs' margins (a 3-state
                                                          test system): fresh pairs beyond outside
                                                          their widened box 0.15% (the model leaf's
                                                          model: 0.08%), with them 0.035%, boxes 21x
                                                          smaller. Cost: leaves 1-2.3x; certify of
                                                          the 4-state, 2-input hanging arm 2 min 7 s
                                                          -> 6 min 10 s (reach-kd 80 -> 253 s, the
                                                          leaves fit in blocks: `_block_fit`, 3 ms a
                                                          leaf), so "auto" keeps it to leaf models of
                                                          at most 31 features (4 states, 1 input:
                                                          the quarter car's certify 3 min 47 s). The
                                                          21 systems ran with a fit per leaf; the
                                                          blocks' fits are the same (the tests)
the leaves fit on the caller's threads (each on its own,  certify on 2 idle cores: the hanging arm
the blocks beyond from their own seeds: the same tube on  (4 states, 2 inputs) with the models
any number of threads), and beyond_models "auto" on up    beyond 4 min 1 s -> 3 min 9 s (reach-kd
to 4 states (before: up to 31 features, which left out    161 -> 113 s), the quarter car 1 min 58 s
every 3-state system with 2 or 3 inputs and every         (reach-kd 70 s). Through certify, 25 / 25
4-state one with 2)                                       / 25 tests under simulate's / a 1 s / a 2
                                                          s wave, on the 8 systems it now turns on
                                                          for (their last figures, of 25 / 25 / 20
                                                          before session 20): hanging arm 0 / 0 / 0
                                                          -> 20 / 2 / 17, aircraft 8 / 0 / 0 -> 25
                                                          / 25 / 3 (22 truths leave the root's 100%
                                                          cap), horizontal arm 23 / 13 / 7 -> 25 /
                                                          25 / 23, ship 25 / 25 / 15 -> 25 / 25 /
                                                          22, three tanks 25 / 25 / 24 (the same),
                                                          bicycle 25 / 25 / 23; the code before
                                                          rerun under the 1 s and 2 s waves:
                                                          unicycle 23 -> 25 and 20 -> 20, rigid
                                                          body 25 -> 24 and 14 -> 15 (the test
                                                          lost: a leaf beyond whose box is 1.7e-7
                                                          wide, the truth 0.4% past its margin).
                                                          Most failed checks left under the 2 s
                                                          wave are truths leaving the root where no
                                                          held-out or excursion state went (the
                                                          rigid body 9-15% beyond the training box)
every leaf beyond also fit on its corners with the input  leaves beyond with a corner (x and u)
box's (`_corner_pairs`: 2^(n+m), at most 128): a smooth   outside their widened box: rigid body
residual peaks there, and uniform samples miss them       94.5% (max 2.15x) -> 0%, aircraft 73%
                                                          (max 2.7x), hanging arm 52%, ship 5%
                                                          before; the rigid body's median widened
                                                          box 4.9e-7 -> 3.8e-7. Through certify, 25
                                                          / 25 / 25 tests: rigid body 25 / 24 / 15
                                                          -> 25 / 25 / 15, aircraft 25 / 25 / 3 ->
                                                          25 / 23 / 3 (its radii about 8% larger at
                                                          1 s: two tests cross D/4 at 0.97 s),
                                                          hanging arm 20 / 2 / 17, unicycle 25 / 25
                                                          / 20, bicycle 25 / 25 / 23 the same,
                                                          crane 25 / 24 / 25 (session 21's). Kept:
                                                          the boxes hold where the assumption says
                                                          they do
a piece's own quadratic remainder also bounded along the  the hanging arm, 3 tests under simulate's
eigenvectors of its forms (`_quadratic_bounds`; interval  wave: the reach set's half-width at 1 s
arithmetic alone before)                                  2.29 / 2.39 / 0.68 -> 1.75 / 1.47 / 0.53
                                                          (without any remainder: 0.79 / 0.60 /
                                                          0.32; margins 0: 0.30 / 0.24 / 0.13).
                                                          With session 22's certificates, 25 / 25 /
                                                          25 tests: the hanging arm 20 / 2 / 17 ->
                                                          21 / 2 / 17 (the EDMD model's own error
                                                          passes D/4 within 1 s in 2 / 21 / 3 of
                                                          them: no sound radius about its
                                                          prediction can pass those), aircraft,
                                                          rigid body, ship, three tanks, bicycle
                                                          the same. Kept. Along the eigenvectors on
                                                          the differences to the other leaves met
                                                          too: 1.61 / 1.40 / 0.51 at 4x the
                                                          propagation's time, not kept
the root 10% of the training range past the furthest      in memory, certify's data, 25 / 25 / 25
held-out, excursion or x0-box state (root_slack "auto",   tests (sound part): ship 25 / 25 / 22 ->
with the models beyond): the failed checks left under     25 / 25 / 25, rigid body 25 / 25 / 21 ->
the 2 s wave on the 3-state systems were truths leaving   25 / 25 / 25, three tanks 25 / 25 / 24 ->
the root 1-7% of the range past the states seen           25 / 25 / 25 (leaves +6-15%); aircraft 25
                                                          / 23 / 3 the same (leaves +1%; its
                                                          truths go 147% past the box, the root's
                                                          cap 100%: at 200%, through certify, 25 /
                                                          21 / 2, its radii past D/4 at 0.8-0.9 s,
                                                          certify 353 s: not kept), hanging arm
                                                          identical (its root at the cap); Van der
                                                          Pol's README flow 7.0 s, 701 / 701 inside
                                                          as before. Through certify (with the row
                                                          before), all of must_hold_tests.py: ship
                                                          25 / 25 / 22 -> 25 / 25 / 25, three tanks
                                                          -> 25 / 25 / 25, rigid body 25 / 25 / 15
                                                          -> 25 / 25 / 19 (the rest calibrated
                                                          shares), bicycle 25 / 25 / 23, unicycle
                                                          25 / 25 / 20 (its prediction allows 20),
                                                          crane 25 / 24 / 25 the same; certify 119-
                                                          242 s at load 2. Kept (a leaf there has a
                                                          model fit and checked on the system's
                                                          step; the earlier 10% past the training
                                                          box, without such models, above: not
                                                          kept)
the slack 10% -> 25% of the range (root_slack "auto"):    in memory, certify's data, 25 / 25 / 25
on a car's lateral dynamics (4 states, unseen_flow.py)    tests (sound part): the car 25 / 3 / 19 ->
failed 22 of 25 tests under the 1 s wave; in the three    25 / 18 / 23 (slack 0.5: 25 / 18 / 24); its
examined its reach sets, 0.16-0.31 wide in the yaw        two left at 0.28-0.31 s under the 2 s wave
rate around truths 3-6% of its range past the data,       end at the root's edge still (their sets
ended at the root's edge at 0.33-0.89 s (D/4 2.6)         0.34 wide in the yaw rate, 57% of its
                                                          range). Bicycle, ship, three tanks, rigid
                                                          body 25 / 25 / 25, unicycle 25 / 25 / 20,
                                                          crane 25 / 24 / 25, aircraft 25 / 23 / 3,
                                                          hanging arm 21 / 2 / 17 the same (the last
                                                          two's roots at the cap: leaves +4% / 0);
                                                          leaves +11-21% on the 3-state systems.
                                                          Through certify: the car 25 / 18 / 23 (its
                                                          certify 171 s at load 2), HIV, the pendula
                                                          25 / 25 / 25, Chua 25 / 25 / 24, the
                                                          cylinder 24 / 2 / 0 (24 / 1 / 0). Kept
a model leaf's residual box also over its corners with    in memory, certify's data, 25 tests x 3
the input box's (``leaf_corners``): a synchronous         waves (sound part) and the fresh checks of
machine with an exciter (unseen_flow.py, session 25)      unseen_flow.py (200 mix + 100 square-wave
failed 1 / 0 / 3 tests on failed checks, its truths'      trajectories): the machine 24 / 25 / 22 ->
residuals 1.02-1.26x the widened boxes in leaves          25 / 25 / 25, violations 11 -> 0; boost
inside the data at the base margin; fresh pairs drawn     converter 16 -> 0, three tanks 13 -> 0,
in those leaves: their models' residuals at the corners   pendula 2 -> 0, SEIR epidemic 4 -> 0, Chua
2-4.6x the boxes fitted on their pairs (at most 3.1-4.2x  and wind turbine 1 -> 0, their counts the
for 20 000 uniform ones)                                  same; radii at 1 s within 3% (the pendula
                                                          +1-3%, the machine's 2 s wave 0.021 ->
                                                          0.018: the margins fell, largest needed
                                                          2.27 -> 0.24); the same
                                                          counts and radii on HIV, the bicycle, the
                                                          car, the rigid body, the wind turbine (0
                                                          violations either way on the first four);
                                                          the crane 25 / 25 / 25 (through certify
                                                          before: 25 / 24 / 25); the pneumatic
                                                          cylinder 25 / 2 / 0 -> 23 / 1 / 0 (its
                                                          square-root flow peaks at the corners: r
                                                          at 1 s 0.35 -> 0.56). The frame of all the
                                                          residuals (corners too) instead of its
                                                          pairs': the same counts. The 6-state
                                                          quadrotor (CLI data): 25 / 25 / 24 -> 25 /
                                                          25 / 25, r at 1 s 0.033 / 0.043 / 0.064 ->
                                                          0.043 / 0.048 / 0.070, violations 40 -> 27
                                                          steps, its fit 347 s either way (side by
                                                          side). Kept
a box per corner of the input box (``corner_inputs``):    in memory as above, the two side by side:
a DC servo with a saturating amplifier (unseen_flow.py,   the servo 0 / 0 / 0 -> 8 / 0 / 5 (median
session 26) kept r <= D/4 for 0.12-0.41 s, its model's    0.24 -> 0.91 s under simulate's wave); the
own error 0.1-0.2 of D/4 = 1.0; without the clip 2.0 s.   car's lateral dynamics 25 / 18 / 23 -> 25
The leaf models, polynomial in u, miss the clip by a      / 24 / 25 (r at 1 s 0.355 -> 0.078); the
bias that the box over all inputs holds both ways; at     cylinder 23 / 1 / 0 -> 25 / 15 / 1 (0.564
u = +-1 alone the servo's boxes are 14x thinner. With     -> 0.182); the bicycle 0.057 -> 0.042; the
the pairs at that input only, the leaves a switch of      tank with a free level 0.0111 -> 0.0097
the input crosses in a transient had none: the first     (fresh check violations 0 -> 1 step of 40
try gave 0.46 s; with 2 x min_held fresh steps at that   000); the pendula, the machine, the platoon,
input in every model leaf, 0.91 s (what is left: its     the wind turbine, the converter, three
Coulomb friction, tanh(20 w), steep at w = 0)            tanks, Chua, the quadrotor's altitude: the
                                                          same counts, radii 0-3% smaller, fresh
                                                          checks 0; Van der Pol's README flow 7.0 s,
                                                          701 / 701, largest r 0.506 either way. The
                                                          fits +6-15% (two at once on 2 cores). Kept
========================================================  =========================================

The 2- to 6-state figures of the tube of the data alone (no ``tube_data``, as `reproduce` fits it)
are printed by ``benchmarks/dimension.py --tube-trajectories 0`` (2026-12-20, 2 cores, load 1.2-1.6:
r <= D/4 over the 3 s test: Van der Pol 3.0 s, 0 of 39 996 check steps violated; Lorenz 3.0 s, 4 of
40 000; cart-pole 1.56 s, 0 of 40 000; quadrotor 3.0 s, 0 of 39 999; peak memory 890 MB); without the
flag it fits as `certify` does, with the tube data. Where it falls short: fast chaotic systems at
this data budget, the two-link arm under gravity (a double pendulum: 0.03-0.26 s through the CLI with
the tube data, 0.01-0.02 s without) and the acrobot (0.29-0.69 s); the last two rows say what bounds
them. On the arm even a local model fit on the 600 pairs nearest the test leaves 0.017 per step (1.7
over 1 s before the dynamics stretch it 6x; D/4 = 9.4). On the acrobot that floor (0.002) would leave
room; its held-out residuals need the leaf boxes widened 5x (6-7% of them outside their leaf's training
box), and only without margins do its tests reach 1 s. On 6-24% of such tests the EDMD prediction
itself leaves D/4 of the truth within 1 s, where no sound radius about it can stay below; on the
hanging two-link arm under a 1 s square wave (its truths 50% of the range past the training box) in 21
of 25 (at 0.54 s median, whatever the RBF centres, their number or the ridge), where its tube passes
2 (2026-12-25).
"""

from __future__ import annotations

import hashlib
import logging
import time

import numpy as np
import scipy.linalg

from koopman_uq.bounds.lifting import check_box
from koopman_uq.engine import caller_threads, limited_threads, map_threads
from koopman_uq.exceptions import ConfigError, DataError, DimensionError, NotFittedError
from koopman_uq.sets import Box
from koopman_uq.sets.zonotope import reduce_generators
from koopman_uq.tubes._common import AssumptionCheck, PropagationCache, cached_fit
from koopman_uq.tubes.base import SOUND, AbstractModelFreeTube, TubeRadius
from koopman_uq.tubes.partition import KDPartition, kd_partition
from koopman_uq.tubes.reach import _upper_pairs, features

logger = logging.getLogger(__name__)

_CACHE = PropagationCache(200_000)  # per-process LRU of propagated reach sets (they ignore the model)
_POOLS = (0.0, 0.5)  # pool="auto" fits both and keeps the one with the smaller validated boxes
_RIDGES = (0.0, 1e-6)  # likewise ridge="auto" (least squares is the tighter fit where the pairs fill a leaf)
# tube_data's pairs join the fit thinned to at most this many per training pair (the measured setting:
# the arm's 750 000 simulated pairs in its box, every other one of them, with 140 000 training pairs)
_TUBE_PAIRS_PER_TRAIN = 5
# the stream of `KDReachTube._with_leaf_samples` (the fit is a function of its inputs)
_SAMPLE_SEED = 12345
_CORNER_SHARE = 0.5  # of the leaf samples' inputs, at a corner of the input box
_SAMPLE_ROWS = 200_000  # the leaves beyond are sampled in blocks of at most this many uniform pairs
# (their corners add at most _MAX_CORNERS a leaf: 64 to 658 for 4 states and 2 inputs)
# the corners (with the input box's) a leaf beyond adds to its fit's pairs, drawn where there are more
_MAX_CORNERS = 128
# corner_inputs "auto": up to this many states and inputs (a table per input corner: 2^m of them, each
# with the leaves' frames, (L, n, n)), and a table only where this many held-out pairs validate it
_MAX_CORNER_STATES, _MAX_CORNER_INPUTS, _MIN_CORNER_HELD = 4, 3, 1000
_CORNER_ATOL = 1e-9  # an input this close to a corner of the input box (relative to its width) is there
# a leaf beyond whose own model's residual box is over this many times the median of theirs is cut in
# two, at most this many rounds (`KDReachTube._beyond_fits`)
_SPLIT_RATIO = 2.0
_SPLIT_ROUNDS = 3
# root_slack="auto" (with the models beyond): the root reaches this fraction of the training range past the
# furthest held-out, excursion or x0-box state (within root_extension); 0.1 left reach sets around truths
# near those states ending at the root (the module docstring's table)
_ROOT_SLACK = 0.25
# beyond_models="auto" is on up to this many states: the leaves beyond the training box grow with the
# dimension (4 states: about 20 000 of them, the 4-state, 2-input hanging arm's fit 113 s in certify, 3
# min 9 s in all, on 2 idle cores; 6 states: the quadrotor's 101 785, 2.7x its leaves, its fit 387 s);
# with at most 4 states the leaf model keeps at most 50 features (`_MAX_AUTO_FEATURES`)
_MAX_BEYOND_STATES = 4
# xu_quadratic="auto" stays off above this many leaf-model features: the fit's cost grows with their
# square (4 states, 2 inputs: 47, fit 87 s with tube data; 6 states, 2 inputs: 86, fit 860 s before
# the fit was made 2.2x faster)
_MAX_AUTO_FEATURES = 50
# a leaf model is fit on at most this many pairs per feature (evenly thinned; its residual box on all):
# with pool 0.5 a leaf of a 6-state partition grows to ~64x its pairs (quadrotor with tube data: fit
# 644 s -> 145 s, the horizontal arm the same: see the table)
_FIT_ROWS_PER_FEATURE = 100
# smallest residual half-width of a leaf, relative to its largest: an axis along which the residuals
# hardly vary (e.g. a state whose dynamics the leaf model gets exactly) would otherwise be violated by
# round-off-sized excursions (measured: 20 of 28 held-out violations on Van der Pol at 1e-9)
_REL_FLOOR = 1e-2
# smallest residual half-width of a leaf, relative to the size of the terms of its residual
# x_next - F theta (rounding makes an error up to ~n_feat x 1e-16 of that size): a leaf model that fits
# exactly (a linear system: RK4 is linear in x and u) has rounding-sized residuals, and fresh ones fell
# outside by rounding alone (measured: a 4-state mass chain, boxes ~2e-16, 7 of 200 square-wave tests
# withdrawn by it; 1e-12 of the terms' size adds ~1e-9 to its radius over 1 s)
_ROUND_FLOOR = 1e-12


def _x0_box(data) -> tuple[np.ndarray, np.ndarray] | None:
    """The box the data's initial states were drawn from, as its provenance records it (None for
    measured data, or a record without one of the data's dimension)."""
    box = (data.system or {}).get("x0_box")
    try:
        lo, hi = (np.asarray(b, dtype=float) for b in box)
    except (TypeError, ValueError):
        return None
    n = data.n_states
    ok = lo.shape == (n,) and hi.shape == (n,) and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    return (lo, hi) if ok and np.all(lo <= hi) else None


def _like_train(data, train, name: str):
    """``data`` (trajectories of the true system passed as option ``name``), checked to have the
    training data's states, inputs and dt (DimensionError otherwise)."""
    if (data.n_states, data.n_inputs) != (train.n_states, train.n_inputs) or data.dt != train.dt:
        raise DimensionError(f"{name} has n={data.n_states}, m={data.n_inputs}, dt={data.dt:g} but the "
                             f"training data n={train.n_states}, m={train.n_inputs}, dt={train.dt:g}")
    return data


def _cover(x0_box, excursions) -> tuple[np.ndarray, np.ndarray] | None:
    """The box the partition's root reaches to (within its cap): the data's x0 box and the excursion
    pairs' states (either may be None)."""
    boxes = [b for b in (x0_box, None if excursions is None else (
        np.minimum(excursions.x.min(axis=0), excursions.x_next.min(axis=0)),
        np.maximum(excursions.x.max(axis=0), excursions.x_next.max(axis=0)))) if b is not None]
    if not boxes:
        return None
    return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)


def _assumption(margin: float, quadratic: bool = True, per_axis: bool = False, corners: int = 0) -> str:
    form = "model (quadratic in x)" if quadratic else "affine model"
    m = "m_ci" if per_axis else "m_c"
    what = "the leaf's margin along axis i of its frame" if per_axis else "the leaf's margin"
    at = ("" if not corners else
          f"; where u_k is one of {corners} corners of the input box, the leaf's box at that input instead")
    return ("the initial state is x0 (or lies in the given initial box), and whenever the true state "
            "x_k lies in a leaf c of the k-d partition the true one-step residual x_{k+1} - f_c(x_k, u_k) "
            f"of that leaf's {form} lies in the leaf's oriented box {{o_c + Q_c y : |y_i| <= "
            f"(1 + 2 {m}) a_ci}} of its training residuals ({m} >= {margin:.4g}: {what}){at}")


class KDReachTube(AbstractModelFreeTube):
    """Reachability tube of the true state on a data-adapted partition (sound under the per-leaf
    residual assumption; see the module docstring).

    Parameters
    ----------
    min_train, min_held : int
        Training and held-out pairs every leaf keeps (held-out: only when ``fit`` gets any); a leaf
        keeps at least ``train_per_feature`` training pairs per feature of its model, too.
    margin : float or "auto"
        Widening of each leaf's residual box (half-widths times ``1 + 2 margin``). "auto": chosen on
        the ``calibration`` data of ``fit`` (see the module docstring); without it
        ``default_margin``, flagged as not validated.
    safety, min_margin, default_margin : float
        See ``margin``.
    rebox_every : int
        Steps between re-boxing the pieces per leaf.
    order : int
        Every piece keeps at most ``order * n`` generators.
    reliable : int
        Held-out pairs a leaf needs for its own need to count in the base margin.
    smooth : float
        Quantile of the neighbours' needed margins a leaf's margin is raised to (0: none, 1: max).
    pool : float or "auto"
        Leaf models and residual boxes from the leaf grown by this fraction of its width on every
        side; "auto": 0 or 0.5, whichever gives the smaller validated boxes on the held-out data, and
        where that is 0, 0.5 for the model leaves whose validated boxes are smaller with it.
    x_degree, u_degree : int
        Features of the leaf model (`koopman_uq.tubes.reach.features`).
    x_quadratic : bool
        Leaf models quadratic in x (the products ``x_i x_j`` added to the features); their curvature
        is bounded soundly in the propagation (`_quadratic_bounds`).
    max_leaves_met : int
        Propagation stops when the reach set's bounding box meets more leaves than this.
    max_pairs : int
        The pieces are re-boxed early when they meet more (piece, leaf) pairs than this in all.
    train_per_feature : float
        See ``min_train``.
    ridge : float or "auto"
        Ridge penalty of the leaf models, relative to the mean squared norm of their normalised
        features (`_ridge_fit`; 0: least squares); "auto": 0 or 1e-6, whichever (with the pool) gives
        the smaller validated boxes on the held-out data.
    xu_quadratic : bool or "auto"
        With ``x_quadratic``: the quadratic forms depend on the input too (the products ``x_i x_j u_k``
        added; ``H(u) = H_0 + sum_k u_k H_k`` at every step), e.g. an arm's inverse inertia times its
        torque, which varies with the configuration. "auto": with ``tube_data`` (the pairs to fill the
        larger model) while the model keeps at most 50 features (4 states and 2 inputs: 47; its fit's
        cost grows with their square).
    refine_held : int
        Model leaves are split further on the held-out states while both halves keep this many
        (`koopman_uq.tubes.partition.kd_partition`): the finer leaves share their model leaf's model
        and residual box, each with its own margin (0: none).
    tube_data : TrajectorySet or None
        Simulated trajectories of the true system (`certify` passes
        `koopman_uq.certify.calibration.CalibrationData.tube_data`: square waves and i.i.d. inputs)
        whose pairs inside the training states' bounding box (state and successor), thinned evenly to at
        most 5 per training pair, join the training pairs for the partition, the leaf models and their
        residual boxes; the margins are still validated on the held-out data alone (None: the training
        pairs only).
    axis_margins : bool or "auto"
        A margin per axis of every leaf's residual frame (``m_ci``), each from the held-out residuals
        along that axis, instead of one per leaf set by its worst axis: an axis the leaf model gets
        almost exactly (a position whose step is its velocity) no longer widens the others. "auto":
        with ``tube_data`` (see the module docstring's table).
    root_extension : float or "auto"
        The partition's root box reaches beyond the training states' bounding box toward the held-out
        states and over the box the data's initial states were drawn from (``train.system["x0_box"]``
        where the data record it: a test starts there), as far as they go but at most this fraction
        of the training states' range on every side (`koopman_uq.tubes.partition.kd_partition`):
        the outer model leaves grow, their models and residual boxes stay fit on the training pairs,
        and the parts beyond the training box are leaves of their own with margins validated on the
        held-out pairs there, so a reach set near the data's edge is not ended at once, nor widened
        inside by what the model misses beyond it (0: the training box; without held-out data it is
        the training box too). "auto": 1.0 with ``excursion_data`` (whose states it then reaches
        toward too), else 0.1 (the reproduction's setting, measured there; see the module docstring's
        table). A model leaf's fit region is its part inside the training box, grown by ``pool``.
    root_slack : float or "auto"
        The root reaches this fraction of the training states' range further than the held-out,
        excursion and x0-box states on every side, within ``root_extension``
        (`koopman_uq.tubes.partition.kd_partition`'s ``slack``): a test's truth a little past the
        furthest state seen is still in a leaf, and so is a reach set around it. "auto": 0.25 where the
        leaves beyond the training box have models of their own (``beyond_models``: fit and checked on
        the system's step there, which no held-out pair need reach), else 0 (measured: the module
        docstring's table).
    excursion_data : TrajectorySet or None
        Held-out trajectories of the true system under inputs that take it where the data seldom go
        (`certify` passes `koopman_uq.certify.calibration.CalibrationData.excursions`: slow square
        waves). The root reaches toward their states (within ``root_extension``), and every leaf's
        margin is raised to hold their pairs in it, times ``safety``; they set neither the base nor
        the neighbours' margins (None: no such trajectories).
    true_step : `koopman_uq.systems.base.OneStep` or None
        The true system's step from any state (`certify` passes it where it simulates). With it, every
        leaf of a first partition of the training pairs gets ``leaf_samples`` x ``min_train`` pairs from
        states uniform in the leaf and inputs uniform in ``true_step.input_box`` (half of them at its
        corners, where square waves hold them); they join the training
        pairs for the partition, the leaf models and their residual boxes (never the margins). None:
        none.
        With it too (and ``beyond_models``), every leaf beyond the training states' box (the root
        extension) gets a model of its own, fit on as many pairs of ``true_step`` from states uniform in
        it and on its corners with the input box's, with the residual box of them all, in place of its
        model leaf's model extrapolated there (its margin still validated on the held-out pairs).
    leaf_samples : float
        See ``true_step`` (0: none).
    beyond_models : bool or "auto"
        See ``true_step``. "auto": on up to 4 states, whatever the inputs (the leaves beyond grow
        with the dimension: about 20 000 of them for 4 states, where `certify` of a hanging two-link
        arm, 2 inputs, takes 3 min 9 s with them on 2 idle cores; 101 785 for the 6-state quadrotor,
        whose fit then takes 387 s, with 2.7x the leaves).
    leaf_corners : bool
        With ``true_step``: the residual box of every model leaf (in the frame of its pairs'
        residuals) also holds its model's residuals at the leaf's corners with the input box's
        (`_corner_bits`: all ``2^(n+m)`` up to 128), where a smooth residual peaks and the pairs seldom
        go; the margins are then validated on the held-out pairs as ever. Why: the leaves' pairs left
        boxes 2-4.6x too thin there, and the margins validated on held-out pairs made up for it only
        on average (measured: the module docstring's table). Tubes saved before it: False.
    corner_inputs : bool or "auto"
        With ``true_step``: for every corner of the input box (a square wave's or a saturated
        controller's input, held), every model leaf also gets a residual box of its model's residuals
        at that input alone (its pairs there and its corners with it; at least ``min_held`` pairs),
        with margins validated on the held-out pairs at that input; a step whose input is that corner
        uses them, where their widened box is smaller than the leaf's own (never larger). Why: a model
        polynomial in u misses a non-smooth input map (an amplifier's saturation) by a bias that the
        box over all inputs must hold both ways, while at one input it is one offset (measured: the
        module docstring's table). "auto": on up to 4 states and 3 inputs. Tubes saved before it: off.
    """

    name = "reach-kd"
    guarantee = SOUND
    _propagations = _CACHE

    def __init__(self, min_train: int = 50, min_held: int = 20, margin: float | str = "auto",
                 safety: float = 2.0, min_margin: float = 0.25, default_margin: float = 1.0,
                 rebox_every: int = 50,
                 smooth: float = 0.5, pool: float | str = "auto",
                 order: int = 16, reliable: int = 200, x_degree: int = 1, u_degree: int = 2,
                 x_quadratic: bool = True, max_leaves_met: int = 2000, max_pairs: int = 5000,
                 ridge: float | str = "auto", train_per_feature: float = 7.0,
                 xu_quadratic: bool | str = "auto", refine_held: int = 0, tube_data=None,
                 axis_margins: bool | str = "auto", root_extension: float | str = "auto",
                 excursion_data=None, true_step=None, leaf_samples: float = 1.0,
                 beyond_models: bool | str = "auto", root_slack: float | str = "auto",
                 leaf_corners: bool = True, corner_inputs: bool | str = "auto"):
        self.min_train = min_train
        self.min_held = min_held
        self.margin = margin
        self.safety = safety
        self.min_margin = min_margin
        self.default_margin = default_margin
        self.rebox_every = rebox_every
        self.smooth = smooth
        self.pool = pool
        self.order = order
        self.reliable = reliable
        self.x_degree = x_degree
        self.u_degree = u_degree
        self.x_quadratic = x_quadratic
        self.max_leaves_met = max_leaves_met
        self.max_pairs = max_pairs
        self.ridge = ridge
        self.train_per_feature = train_per_feature
        self.xu_quadratic = xu_quadratic
        self.refine_held = refine_held
        self.tube_data = tube_data
        self.axis_margins = axis_margins
        self.root_extension = root_extension
        self.excursion_data = excursion_data
        self.true_step = true_step
        self.leaf_samples = leaf_samples
        self.beyond_models = beyond_models
        self.root_slack = root_slack
        self.leaf_corners = leaf_corners
        self.corner_inputs = corner_inputs

    # --- fitting -----------------------------------------------------------------------------------

    def fit(self, model, train, calibration=None):
        """Partition, leaf models and residual boxes on ``train``; margins on ``calibration``.

        The tube describes the true system, not ``model`` (which is ignored): a fit on the same data
        and options (e.g. for every model of a reproduction) is reused from a per-process cache.
        """
        # one BLAS thread: thousands of leaf fits on small matrices, where a second thread spin-waits
        # (the 4-state, 2-input hanging arm's fit in `certify`: 417 s with the default two, 80 s with one);
        # instead, the leaves are fit on as many threads as the caller allows (numpy's work in them
        # releases the GIL; a sweep worker's one thread: one)
        self._threads = caller_threads()
        with limited_threads(1, blas_only=True):
            cached_fit(self, train, calibration, self._fit)
        logger.info("reach-kd tube: %d leaves, %d simulated pairs and %d leaf samples joined, margin %.4g "
                    "(%s), %.2f s", self.partition_.n_leaves, self.n_tube_pairs_, self.n_leaf_samples_,
                    self.margin_, self.margin_source_, self.fit_time_s_)
        return self

    def _resolved(self, option: str, n: int | None = None, m: int | None = None) -> bool:
        """An option that may be "auto": on where ``tube_data`` is given; ``xu_quadratic`` only while
        the leaf model keeps at most `_MAX_AUTO_FEATURES` features for ``n`` states, ``m`` inputs;
        ``beyond_models`` while ``n`` is at most `_MAX_BEYOND_STATES` (the leaves beyond the training
        box grow with the dimension; no tube data needed)."""
        value = getattr(self, option)
        if isinstance(value, str):
            if value != "auto":
                raise ConfigError(f"{option} must be true, false or 'auto', got {value!r}")
            if option == "beyond_models":
                return n is not None and n <= _MAX_BEYOND_STATES
            if option == "corner_inputs":
                return n is not None and n <= _MAX_CORNER_STATES and m is not None and m <= _MAX_CORNER_INPUTS
            if option != "xu_quadratic" or n is None:
                return self.tube_data is not None
            size = features(np.zeros((0, n)), np.zeros((0, m)), self.x_degree, self.u_degree,
                            self.x_quadratic, self.x_quadratic).shape[1]
            return self.tube_data is not None and size <= _MAX_AUTO_FEATURES
        return bool(value)

    def _fit(self, train, calibration) -> None:
        if int(self.rebox_every) < 1:
            raise ConfigError(f"rebox_every must be >= 1 step, got {self.rebox_every}")
        if not float(self.leaf_samples) >= 0:
            raise ConfigError(f"leaf_samples must be >= 0 (pairs per leaf, x min_train), got "
                              f"{self.leaf_samples}")
        n, m = train.n_states, train.n_inputs
        self.xu_quadratic_ = self._resolved("xu_quadratic", n, m)
        self.axis_margins_ = self._resolved("axis_margins")
        if calibration is not None and calibration.n_states != n:
            raise DimensionError(f"calibration has {calibration.n_states} states, train {n}")
        p, held = self._fit_and_margin_pairs(train, calibration)
        self.n_leaf_samples_ = 0
        flat = np.flatnonzero(p.x.max(axis=0) == p.x.min(axis=0))
        if flat.size:  # the root box has no width there: every reach set would leave it at step 1
            names = [train.state_names[i] if i < len(train.state_names) else f"x{i}" for i in flat]
            values = ", ".join(f"{p.x[0, i]:g}" for i in flat)
            raise DataError(f"reach-kd: state(s) {', '.join(names)} take a single value in every training "
                            f"state ({values}): the partition has no width there, so no reach set can stay "
                            "inside it; drop such states from the data")
        self.n_states_, self.n_inputs_, self.dt_ = n, m, float(train.dt)
        n_feat = self._phi(p.x[:0], p.u[:0]).shape[1]
        min_train = max(int(self.min_train), int(round(float(self.train_per_feature) * n_feat)), n + 2)
        use_held = held is not None and self.margin == "auto"
        if self.true_step is not None and float(self.leaf_samples) > 0:
            p = self._with_leaf_samples(p, held.x if use_held else None, min_train)
        F = self._phi(p.x, p.u)  # once, on all the fit pairs (the largest array of the fit)
        excursions = self._excursion_pairs(train) if use_held else None
        extension = self._root_extension()
        self.root_extension_ = extension if use_held else 0.0  # as applied: none without held-out data
        # the leaves beyond the training box with models of their own (the same for every pool and
        # ridge); as applied: only with the system's step to draw their pairs from
        self.beyond_models_ = (self.true_step is not None and float(self.leaf_samples) > 0
                               and self._resolved("beyond_models", n))
        self.root_slack_ = self._root_slack() if use_held else 0.0
        self.partition_ = kd_partition(p.x, held.x if use_held else None, min_train, int(self.min_held),
                                       int(self.refine_held) if use_held else 0, self.root_extension_,
                                       cover=_cover(_x0_box(train), excursions), slack=self.root_slack_)
        pools = _POOLS if self.pool == "auto" else (float(self.pool),)
        if not all(q >= 0 for q in pools):
            raise ConfigError(f"pool must be >= 0 or 'auto', got {self.pool!r}")
        ridges = _RIDGES if self.ridge == "auto" else (float(self.ridge),)
        if not all(r >= 0 for r in ridges):
            raise ConfigError(f"ridge must be >= 0 or 'auto', got {self.ridge!r}")
        own, beyond = np.zeros(0, dtype=np.int64), None
        self.n_beyond_samples_ = 0
        if self.beyond_models_:
            own, beyond = self._beyond_fits(min_train, n_feat, min(ridges))
        self.own_model_ = np.zeros(self.partition_.n_leaves, dtype=bool)
        self.own_model_[own] = True
        # the held-out pairs' leaves and features: the same for every (pool, ridge) tried
        held_by_leaf = None if held is None else self._by_leaf(held.x, held.u)
        excursions_by_leaf = None if excursions is None else self._by_leaf(excursions.x, excursions.u)
        corners = (self._model_leaf_corners() if self.true_step is not None and bool(self.leaf_corners)
                   else None)
        tried = []
        for q in pools:
            # the leaf pairs, normalised features and their map to the raw ones, once per pool
            for rg, models in zip(ridges, self._leaf_models(p, F, q, ridges, corners), strict=True):
                self.pool_, self.ridge_ = q, rg
                if own.size:
                    for a, b in zip(models, beyond[:4], strict=True):
                        a[own] = b
                self.theta_, self.offset_, self.frame_, self.half_ = models
                self._set_margins(held, held_by_leaf)
                if excursions is not None:
                    self._raise_to_excursions(excursions, excursions_by_leaf)
                if own.size:  # and every leaf with its own model to what its fresh samples need
                    self._raise_own(own, beyond[4])
                # the average size of the validated residual boxes the held-out pairs meet: what every
                # step adds to the reach set
                score = self._box_size(held) if held is not None else 0.0
                tried.append((score, dict(self.__dict__)))
        best = min(range(len(tried)), key=lambda i: tried[i][0])
        self.__dict__.update(tried[best][1])
        if len(tried) > 1:
            self.margin_source_ += (f"; pool {self.pool_:g} (of {list(pools)}), ridge {self.ridge_:g} (of "
                                    f"{list(ridges)}): the smaller validated residual boxes on the "
                                    "held-out pairs")
            # per model leaf the larger pool where it validates smaller boxes (never the smaller pool:
            # chosen per leaf on the held-out pairs that validate it, that lost elsewhere; the table)
            wider = [state for _, state in tried
                     if state["pool_"] > self.pool_ and state["ridge_"] == self.ridge_]
            if held is not None and wider:
                self._widen_pools(wider)
        if own.size:
            self.margin_source_ += (f"; {own.size} leaves beyond the training box with models of their "
                                    f"own ({self.n_beyond_samples_} pairs of the system's step)")
        self.corner_u_, self.corner_tables_ = np.zeros((0, m)), ()
        if self.true_step is not None and use_held and self._resolved("corner_inputs", n, m):
            self._fit_corner_tables(p, F, held, excursions)
        self._prepare()

    def _fit_corner_tables(self, p, F, held, excursions) -> None:
        """Per corner of the input box with `_MIN_CORNER_HELD` held-out pairs there, a table of
        residual boxes ``(offset (L, n), frame (L, n, n), half (L, n), margin (L,) or (L, n))``: every
        model leaf gets the box of its model's residuals at that input, at its fit pairs there, at 2 x
        ``min_held`` steps of ``true_step`` from states uniform in it and at its corners, with margins
        validated on the held-out (and excursion) pairs there; the leaves with models of their own,
        any whose samples mostly diverge and any whose widened box would not be smaller keep their own
        (see ``corner_inputs``). Sets ``corner_u_ (C, m)`` and ``corner_tables_``. The samples'
        features take leaves x (2 min_held + 2^n) x features floats at once (0.5 GB for 20 000 model
        leaves of 4 states, per corner in turn)."""
        start = time.perf_counter()
        part = self.partition_
        n = self.n_states_
        u_lo, u_hi = (np.asarray(b, dtype=float) for b in self.true_step.input_box)
        corners = np.where(_corner_bits(u_lo.size, None) > 0, u_hi, u_lo)
        leaf = part.locate(p.x)
        inside = leaf >= 0
        shared = inside & ~self.own_model_[np.maximum(leaf, 0)]  # the leaves with their model leaf's model
        group = np.where(shared, part.model_of[np.maximum(leaf, 0)], -1)
        Lm = int(part.model_of.max()) + 1
        # every model leaf's model is that of its leaves (one of them stands for it) and its box's corners
        rep = np.full(Lm, -1)
        mine = np.flatnonzero(~self.own_model_)
        rep[part.model_of[mine]] = mine
        m_lo, m_hi = self._model_leaf_boxes()
        bits = _corner_bits(n, np.random.default_rng((_SAMPLE_SEED + 4,)))
        xc = np.where(bits[None] > 0, m_hi[:, None], m_lo[:, None])  # (Lm, Cx, n)
        general = (self.offset_, self.frame_, self.half_, self.leaf_margin_)
        widened = np.linalg.norm(self._widened(), axis=1)
        keep = (self.margin_, self.margin_source_, self.needed_margin_)
        used, tables, notes = [], [], []
        rng = np.random.default_rng((_SAMPLE_SEED + 5,))
        good = np.flatnonzero(rep >= 0)
        k = 2 * int(self.min_held)
        for cu in corners:
            at_held = _at_input(held.u, cu, u_lo, u_hi)
            if at_held.sum() < _MIN_CORNER_HELD:
                continue
            rows = np.flatnonzero(_at_input(p.u, cu, u_lo, u_hi) & (group >= 0))
            rows = rows[np.argsort(group[rows], kind="stable")]
            cuts = np.searchsorted(group[rows], np.arange(Lm + 1))
            # every model leaf's own pairs at this input are few where the trajectories pass it only in a
            # transient (a state that a switch of the input leaves): as many of the system's step from
            # states uniform in it as `min_held` x 2, and its corners, all at this input
            uniform = rng.uniform(m_lo[good, None], m_hi[good, None], (good.size, k, n))
            x_s = np.concatenate([uniform, xc[good]], axis=1)
            flat = x_s.reshape(-1, n)
            u_s = np.broadcast_to(cu, (flat.shape[0], cu.size))
            xn_s = self.true_step(flat, u_s, rng).reshape(x_s.shape)
            F_s = self._phi(flat, u_s).reshape(good.size, x_s.shape[1], F.shape[1])
            offset, frame, half = (a.copy() for a in general[:3])
            new_of = np.full(Lm, False)
            boxes = {}
            for i, g in enumerate(good):
                sl = rows[cuts[g]:cuts[g + 1]]
                theta = self.theta_[rep[g]]
                ok = np.all(np.isfinite(xn_s[i]), axis=1)
                Fi = np.concatenate([F[sl], F_s[i][:k][ok[:k]]])
                x_next = np.concatenate([p.x_next[sl], xn_s[i][:k][ok[:k]]])
                if x_next.shape[0] < int(self.min_held):  # the step diverges over most of the leaf
                    continue
                size = float(np.abs(x_next).max(initial=0.0)) + float(
                    (np.abs(Fi).max(axis=0) @ np.abs(theta)).max(initial=0.0))
                extra = xn_s[i][k:][ok[k:]] - F_s[i][k:][ok[k:]] @ theta
                boxes[g] = _residual_box(x_next - Fi @ theta, size, extra)
                new_of[g] = True
            leaves = np.flatnonzero(~self.own_model_ & new_of[part.model_of])
            for c in leaves:
                offset[c], frame[c], half[c] = boxes[part.model_of[c]]
            # margins on the held-out (and excursion) pairs at this input, as the leaves' own are
            self.offset_, self.frame_, self.half_ = offset, frame, half
            self._set_margins(held.subset(at_held))
            if excursions is not None:
                at_exc = _at_input(excursions.u, cu, u_lo, u_hi)
                if at_exc.any():
                    self._raise_to_excursions(excursions.subset(at_exc), None)
            margin = self.leaf_margin_.reshape(part.n_leaves, -1).copy()
            own_margin = general[3].reshape(part.n_leaves, -1)
            # a leaf keeps its own box where that is not larger (or it has no box at this input)
            smaller = np.zeros(part.n_leaves, dtype=bool)
            smaller[leaves] = np.linalg.norm(_widen(half[leaves], margin[leaves]), axis=1) < widened[leaves]
            for a, b in ((offset, general[0]), (frame, general[1]), (half, general[2]),
                         (margin, own_margin)):
                a[~smaller] = b[~smaller]
            used.append(cu)
            tables.append((offset, frame, half, margin if self.axis_margins_ else margin[:, 0]))
            notes.append(f"{int(smaller.sum())} at u = {np.array2string(cu, precision=3, separator=',')}")
        self.offset_, self.frame_, self.half_, self.leaf_margin_ = general
        self.margin_, self.margin_source_, self.needed_margin_ = keep
        self.corner_u_ = np.array(used).reshape(-1, u_lo.size)
        self.corner_input_box_ = (u_lo, u_hi)
        self.corner_tables_ = tuple(tables)
        if tables:
            self.margin_source_ += ("; leaves with boxes of their own at the input box's corners "
                                    f"(validated there): {', '.join(notes)} "
                                    f"({time.perf_counter() - start:.1f} s)")

    def _table_of(self, u: np.ndarray) -> np.ndarray:
        """Per input ``u (T, m)``: the index of the corner table it uses (`corner_inputs`), -1 for none."""
        idx = np.full(u.shape[0], -1)
        if len(self.corner_tables_):
            u_lo, u_hi = self.corner_input_box_
            for j, cu in enumerate(self.corner_u_):
                idx[(idx < 0) & _at_input(u, cu, u_lo, u_hi)] = j
        return idx

    def _table(self, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(offset, frame, widened)`` of the leaves' boxes: their own (j = -1) or corner table j's."""
        if j < 0:
            return self.offset_, self.frame_, self.widened_
        return self.corner_tables_[j][0], self.corner_tables_[j][1], self.corner_widened_[j]

    def _raise_own(self, own: np.ndarray, need: np.ndarray) -> None:
        """The margins of the leaves ``own`` (with models of their own) at least ``safety`` x ``need``
        ``(len(own), n)``, what the fresh samples drawn in them need per axis of their frames."""
        need = need if self.axis_margins_ else need.max(axis=1)
        margin = self.leaf_margin_.copy()
        margin[own] = np.maximum(margin[own], float(self.safety) * need)
        self.leaf_margin_ = margin

    def _widen_pools(self, wider) -> None:
        """A model leaf takes the fit of a larger pool (``wider``: fitted states with the chosen ridge)
        where its validated boxes there are smaller on its leaves (their mean 2-norm, over its leaves
        inside the training box where it has any): model, residual box and margins together."""
        part = self.partition_
        model_of, inside = part.model_of, ~part.beyond_of
        Lm = int(model_of.max()) + 1
        has_inside = np.bincount(model_of[inside], minlength=Lm) > 0
        use = inside | ~has_inside[model_of]

        def size(state):
            per_leaf = np.linalg.norm(_widen(state["half_"], state["leaf_margin_"]), axis=1)
            total = np.bincount(model_of[use], weights=per_leaf[use], minlength=Lm)
            return total / np.maximum(np.bincount(model_of[use], minlength=Lm), 1)

        states = [dict(self.__dict__), *wider]
        sizes = np.array([size(state) for state in states])
        own = np.argmin(sizes, axis=0)  # per model leaf; ties keep the chosen pool
        choice = own[model_of]
        for key in ("theta_", "offset_", "frame_", "half_", "leaf_margin_"):
            stacked = np.stack([state[key] for state in states])
            setattr(self, key, stacked[choice, np.arange(choice.size)])
        self.needed_margin_ = float(max(states[i]["needed_margin_"] for i in np.unique(own)))
        self.margin_ = float(min(states[i]["margin_"] for i in np.unique(own)))
        moved = [f"{int((own == i).sum())} of {Lm} model leaves at pool {states[i]['pool_']:g}"
                 for i in range(1, len(states))]
        self.margin_source_ += f"; {', '.join(moved)} (their validated boxes smaller there)"

    def _with_leaf_samples(self, p, held_x, min_train: int):
        """``p`` and ``leaf_samples`` x ``min_train`` pairs of ``true_step`` in every leaf of the partition
        of ``p`` alone (no root extension): states uniform in the leaf, inputs uniform in the input box
        or, for half of them, at one of its corners (drawn uniformly).
        Why: a leaf's model must hold in all of it, and where the trajectories are sparse (the leaves
        are large there) their pairs fill a corner of it; a leaf with pairs all over it gets a residual
        box that covers it and splits where the dynamics need it (measured: the table)."""
        first = kd_partition(p.x, held_x, min_train, int(self.min_held))
        k = int(round(float(self.leaf_samples) * min_train))
        x, u, x_next = self._samples(first.lo, first.hi, k, np.random.default_rng(_SAMPLE_SEED))
        ok = np.all(np.isfinite(x_next), axis=1)  # a step that diverges tells the fit nothing
        self.n_leaf_samples_ = int(ok.sum())
        steps = np.zeros(self.n_leaf_samples_, dtype=p.step.dtype)  # each its own one-step trajectory
        return p.joined(type(p)(x=x[ok], u=u[ok], x_next=x_next[ok], step=steps,
                                trajectory=np.arange(self.n_leaf_samples_)))

    def _samples(self, lo: np.ndarray, hi: np.ndarray, k: int, rng):
        """``k`` pairs of ``true_step`` in each box ``[lo, hi] (B, n)``, box by box: states uniform in
        it, inputs uniform in the input box or, for half of them, at one of its corners (drawn
        uniformly); ``x, u, x_next`` with ``B k`` rows (non-finite rows where the step diverges)."""
        n = lo.shape[1]
        x = rng.uniform(lo[:, None, :], hi[:, None, :], size=(lo.shape[0], k, n)).reshape(-1, n)
        u_lo, u_hi = (np.asarray(b, dtype=float) for b in self.true_step.input_box)
        u = rng.uniform(u_lo, u_hi, size=(x.shape[0], u_lo.size))
        # half of them at the input box's corners, where a square wave holds the input and a model
        # polynomial in u errs most (all uniform: the rotary pendulum's 2 s-wave checks failed, 4 of 10)
        corner = rng.random(x.shape[0]) < _CORNER_SHARE
        u[corner] = np.where(rng.random((int(corner.sum()), u_lo.size)) < 0.5, u_lo, u_hi)
        return x, u, self.true_step(x, u, rng)

    def _beyond_fits(self, min_train: int, n_feat: int, ridge: float) -> tuple[np.ndarray, tuple]:
        """Every leaf beyond the training states' box its own model, fit on ``leaf_samples`` x
        ``min_train`` pairs of ``true_step`` from states uniform in it (`_samples`) and on its corners
        with the input box's (`_corner_pairs`), with ``ridge`` (the smallest tried: least squares where
        it is "auto", they fill the leaf), with the residual box of them all; as many fresh pairs give
        the margins it needs (per axis of its frame; `_raise_own` takes ``safety`` x that).
        A leaf whose box is over `_SPLIT_RATIO` x the median of theirs is cut in two at its middle
        across its widest side (relative to the training range) and each half fit anew, up to
        `_SPLIT_ROUNDS` times. Sets the partition so cut; returns the leaves with their own models
        (index array) and ``(theta, offset, frame, half, need)`` of them.
        Why: a model leaf's model fit inside the box extrapolates there, and its residuals beyond (a
        third of the aircraft's leaves beyond held them outside the margins validated there) far
        exceed those of a model fit where the leaf is (10-40x); the leaves beyond are cut in bands
        only, and one can span the training range (see the table). A leaf whose samples mostly
        diverge keeps its model leaf's model."""
        k = int(round(float(self.leaf_samples) * min_train))
        part = self.partition_
        span = part.hi[~part.beyond_of].max(axis=0) - part.lo[~part.beyond_of].min(axis=0)
        fits, todo, target = {}, np.flatnonzero(part.beyond_of), None
        for rounds in range(_SPLIT_ROUNDS + 1):
            new = self._own_fits(part, todo, k, (rounds,), ridge)
            fits.update(new)
            size = {c: float(np.linalg.norm(f[3])) for c, f in new.items()}
            if target is None and size:
                target = _SPLIT_RATIO * float(np.median(list(size.values())))
            wide = np.array([c for c, v in size.items() if v > target], dtype=np.int64)
            if rounds == _SPLIT_ROUNDS or not wide.size:
                break
            d = np.argmax((part.hi[wide] - part.lo[wide]) / np.where(span > 0, span, 1.0), axis=1)
            part, halves = part.split(wide, d, (part.lo[wide, d] + part.hi[wide, d]) / 2)
            todo = np.concatenate([wide, halves])
            logger.info("reach-kd: %d of %d leaves beyond the training box cut in two (round %d)",
                        wide.size, int(part.beyond_of.sum()) - wide.size, rounds + 1)
        self.partition_ = part
        self.n_beyond_samples_ = int(sum(f[-1] for f in fits.values()))
        own = np.array(sorted(fits), dtype=np.int64)
        n = span.size
        shapes = ((0, n_feat, n), (0, n), (0, n, n), (0, n), (0, n))
        return own, tuple(np.array([fits[c][j] for c in own]) if own.size else np.zeros(shapes[j])
                          for j in range(5))

    def _own_fits(self, part, leaves: np.ndarray, k: int, seed: tuple, ridge: float) -> dict:
        """Per leaf of ``leaves`` (those whose finite samples fill its features twice, and with a fresh
        one): its model, residual box, the margins its fresh samples need and the number of its pairs
        ``(theta, offset, frame, half, need, count)``. The leaves of a block are fit at once, as
        `_ridge_fit` and `_residual_box` fit one (thousands of them: per leaf, the calls cost more than
        the arithmetic); the blocks draw their samples from ``seed`` and their place, and run on the
        caller's threads (``true_step`` is called from them)."""
        n, u_box = part.lo.shape[1], self.true_step.input_box
        m = np.asarray(u_box[0]).size
        # the corners of every leaf (with the input box's) its fit adds, the same pattern for all
        bits = _corner_bits(n + m, np.random.default_rng((_SAMPLE_SEED + 2, *seed)))
        kf = k + bits.shape[0]  # the fit's pairs per leaf
        chunk = max(1, _SAMPLE_ROWS // max(2 * k, 1))  # leaves drawn at once: the samples' memory bounded

        def fit_block(start: int) -> dict:
            out = {}
            block = leaves[start:start + chunk]
            B = block.size
            # its own draws: the same fit on any number of threads
            rng = np.random.default_rng((_SAMPLE_SEED + 1, *seed, start))
            lo, hi = part.lo[block], part.hi[block]
            x, u, x_next = (a.reshape(B, 2 * k, -1) for a in self._samples(lo, hi, 2 * k, rng))
            xc, uc = _corner_pairs(lo, hi, *u_box, bits)
            xnc = self.true_step(xc.reshape(-1, n), uc.reshape(-1, m), rng).reshape(B, -1, n)
            # the fit's pairs: k uniform in the leaf and its corners (with the input's corners), where a
            # smooth residual is largest (without them: the rigid body's leaves beyond, 94% with a
            # corner outside the widened box); the fresh ones: k more uniform
            x, u, x_next = (np.concatenate([a[:, :k], c, a[:, k:]], axis=1)
                            for a, c in ((x, xc), (u, uc), (x_next, xnc)))
            finite = np.all(np.isfinite(x_next), axis=2)
            x_next = np.where(finite[:, :, None], x_next, 0.0)
            F = self._phi(x.reshape(-1, n), u.reshape(-1, m)).reshape(B, x.shape[1], -1)  # once per block
            use, fresh = finite[:, :kf], finite[:, kf:]
            ok = (use.sum(axis=1) >= 2 * F.shape[2]) & fresh.any(axis=1)
            if not ok.any():
                return out
            fits = self._block_fit(x[ok, :kf], u[ok, :kf], x_next[ok, :kf], F[ok, :kf], use[ok],
                                   lo[ok], hi[ok], ridge)
            theta, offset, frame, half = fits
            # |y_i| <= (1 + 2 m) a_i  <=>  m >= (|y_i| / a_i - 1) / 2, per axis of the frame
            r = x_next[ok, kf:] - np.matmul(F[ok, kf:], theta) - offset[:, None, :]
            y = np.where(fresh[ok][:, :, None], np.abs(np.matmul(r, frame)) / half[:, None, :], 0.0)
            need = np.maximum((y.max(axis=1) - 1) / 2, 0.0)
            count = use[ok].sum(axis=1) + fresh[ok].sum(axis=1)
            for j, c in enumerate(block[ok]):
                out[int(c)] = (theta[j], offset[j], frame[j], half[j], need[j], int(count[j]))
            return out

        fits = {}
        for out in map_threads(fit_block, range(0, leaves.size, chunk), self._threads):
            fits.update(out)
        return fits

    def _block_fit(self, x, u, x_next, F, use, lo, hi, ridge: float):
        """`_ridge_fit` and `_residual_box` of many leaves at once: pairs ``x (B, P, n)``, ``u (B, P,
        m)``, ``x_next (B, P, n)`` with features ``F (B, P, f)``, the rows ``use (B, P)`` only (the
        others are ignored), fit regions ``[lo, hi] (B, n)``; returns ``theta (B, f, n)``, ``offset
        (B, n)``, ``frame (B, n, n)``, ``half (B, n)``."""
        B, P, n = x.shape
        f = F.shape[2]
        w = use[:, :, None].astype(float)
        mid, scale = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-300)
        T = self._feature_map(mid, scale, np.abs(u * w).max(axis=1), f)  # Fn = F T: normalised features
        Fn = np.matmul(F, T) * w
        target = (x_next - x) * w
        if ridge > 0:
            energy = np.einsum("bij,bij->b", Fn, Fn) / f
            G = np.matmul(np.swapaxes(Fn, 1, 2), Fn) + (ridge * energy)[:, None, None] * np.eye(f)
            theta_n = np.linalg.solve(G, np.matmul(np.swapaxes(Fn, 1, 2), target))
        else:  # least squares: the normal equations of the columns scaled to unit norm (the samples fill
            # the region, so they are well conditioned), a rounding-sized ridge against exact collinearity
            c = np.maximum(np.sqrt(np.einsum("bpf,bpf->bf", Fn, Fn)), 1e-300)
            Fs = Fn / c[:, None, :]
            G = np.matmul(np.swapaxes(Fs, 1, 2), Fs) + 1e-12 * np.eye(f)
            theta_n = np.linalg.solve(G, np.matmul(np.swapaxes(Fs, 1, 2), target)) / c[:, :, None]
        theta = np.matmul(T, theta_n)
        theta[:, :n] += np.eye(n)  # the raw features begin with x
        r = x_next - np.matmul(F, theta)
        size = np.abs(x_next * w).max(axis=(1, 2)) + np.max(
            np.matmul(np.abs(F * w).max(axis=1)[:, None, :], np.abs(theta))[:, 0], axis=1)
        # `_residual_box`, per leaf over its rows: the principal axes of the residuals, the box in them
        mean = (r * w).sum(axis=1) / w.sum(axis=1)
        _, _, Vt = np.linalg.svd((r - mean[:, None, :]) * w, full_matrices=False)
        frame = np.swapaxes(Vt, 1, 2)
        y = np.matmul(r, frame)
        y_lo = np.where(use[:, :, None], y, np.inf).min(axis=1)
        y_hi = np.where(use[:, :, None], y, -np.inf).max(axis=1)
        floor = np.maximum(np.maximum(_REL_FLOOR * (y_hi - y_lo).max(axis=1) / 2, _ROUND_FLOOR * size),
                           1e-300)
        half = np.maximum((y_hi - y_lo) / 2, floor[:, None])
        offset = np.matmul(frame, ((y_lo + y_hi) / 2)[:, :, None])[:, :, 0]
        return theta, offset, frame, half

    def _feature_map(self, mid: np.ndarray, scale: np.ndarray, u_max: np.ndarray, f: int) -> np.ndarray:
        """``T (B, f, f)`` with ``phi(x, u) T = phi((x - mid) / scale, u)`` for regions ``mid, scale (B,
        n)``: `_normaliser`'s closed form, else least squares on generic points of each region (inputs
        up to ``u_max (B, m)`` + 1 in size), where the raw features do not span the normalised ones in
        closed form."""
        T = self._normaliser(mid, scale, u_max.shape[1])
        if T is not None:
            return T
        B, n, m = mid.shape[0], mid.shape[1], u_max.shape[1]
        g = np.random.default_rng(0)
        xi = g.uniform(-1, 1, (3 * f, n))
        us = g.uniform(-1, 1, (3 * f, m))[None] * (u_max + 1)[:, None, :]
        xs = mid[:, None, :] + scale[:, None, :] * xi[None]
        A = self._phi(xs.reshape(-1, n), us.reshape(-1, m)).reshape(B, 3 * f, f)
        Z = self._phi(np.broadcast_to(xi, (B, 3 * f, n)).reshape(-1, n), us.reshape(-1, m))
        return np.matmul(np.linalg.pinv(A), Z.reshape(B, 3 * f, f))

    def _normaliser(self, mid: np.ndarray, scale: np.ndarray, m: int) -> np.ndarray | None:
        """``T (B, f, f)`` with ``phi(x, u) T = phi((x - mid) / scale, u)`` for regions ``mid, scale (B,
        n)``, in closed form (`koopman_uq.tubes.reach.features`' columns; ``z_i = (x_i - mid_i) / s_i``
        expanded), or None where the raw features do not span the normalised ones (``z_i u^j`` needs
        ``u^j``; ``z_a z_b u_k`` needs ``x_a u_k`` and ``u_k``)."""
        n, dx, du = mid.shape[1], int(self.x_degree), int(self.u_degree)
        xq = bool(self.x_quadratic)
        xuq = xq and bool(self._xu(n, m))
        if m and (dx > du or xuq and min(dx, du) < 1):
            return None
        pairs = _upper_pairs(n)
        col_xu = [n + (j - 1) * n * m for j in range(1, dx + 1)]  # x (x) u^j: column i m + k within
        col_u = [n * (1 + m * dx) + (j - 1) * m for j in range(1, du + 1)]  # u^j: column k within
        one = n * (1 + m * dx) + m * du
        col_xx = one + 1
        col_xxu = col_xx + len(pairs[0])
        f = col_xxu + (len(pairs[0]) * m if xuq else 0) if xq else one + 1
        B = mid.shape[0]
        T = np.zeros((B, f, f))
        inv, shift = 1.0 / scale, -mid / scale
        i = np.arange(n)
        T[:, i, i], T[:, one, i] = inv, shift  # z_i = x_i / s_i - mid_i / s_i
        for j in range(1, dx + 1):
            for k in range(m):
                g = col_xu[j - 1] + i * m + k
                T[:, g, g], T[:, col_u[j - 1] + k, g] = inv, shift
        rest = np.arange(n * (1 + m * dx), one + 1)
        T[:, rest, rest] = 1.0  # u^j and the constant
        if xq:
            a, b = pairs
            q = inv[:, a] * inv[:, b]
            for p in range(a.size):  # z_a z_b = (x_a x_b - mid_b x_a - mid_a x_b + mid_a mid_b) / (s_a s_b)
                g = col_xx + p
                T[:, g, g] = q[:, p]
                T[:, a[p], g] += -mid[:, b[p]] * q[:, p]
                T[:, b[p], g] += -mid[:, a[p]] * q[:, p]
                T[:, one, g] += mid[:, a[p]] * mid[:, b[p]] * q[:, p]
                for k in range(m if xuq else 0):  # the same times u_k: x u_k and u_k for x and 1
                    g = col_xxu + p * m + k
                    T[:, g, g] = q[:, p]
                    T[:, col_xu[0] + a[p] * m + k, g] += -mid[:, b[p]] * q[:, p]
                    T[:, col_xu[0] + b[p] * m + k, g] += -mid[:, a[p]] * q[:, p]
                    T[:, col_u[0] + k, g] += mid[:, a[p]] * mid[:, b[p]] * q[:, p]
        return T

    def _root_extension(self) -> float:
        """``root_extension`` as resolved: "auto" is 1.0 with ``excursion_data``, else 0.1."""
        value = self.root_extension
        if isinstance(value, str):
            if value != "auto":
                raise ConfigError(f"root_extension must be a fraction >= 0 or 'auto', got {value!r}")
            return 1.0 if self.excursion_data is not None else 0.1
        return float(value)

    def _root_slack(self) -> float:
        """``root_slack`` as resolved: "auto" is `_ROOT_SLACK` with the models beyond the training box
        (``beyond_models_``), else 0."""
        value = self.root_slack
        if isinstance(value, str):
            if value != "auto":
                raise ConfigError(f"root_slack must be a fraction >= 0 or 'auto', got {value!r}")
            return _ROOT_SLACK if self.beyond_models_ else 0.0
        if isinstance(value, bool) or not float(value) >= 0:
            raise ConfigError(f"root_slack must be a fraction >= 0 or 'auto', got {value!r}")
        return float(value)

    def _excursion_pairs(self, train):
        """The pairs of ``excursion_data`` (None without it), checked against the training data."""
        if self.excursion_data is None:
            return None
        return _like_train(self.excursion_data, train, "excursion_data").pairs()

    def _raise_to_excursions(self, pairs, by_leaf) -> None:
        """Every leaf's margin at least ``safety`` x the smallest margin that holds the excursion pairs
        in it: their own leaf only (they neither set the base nor reach the neighbours: they go where
        the data seldom do, and raising every margin to them shortened the tubes elsewhere)."""
        L = self.partition_.n_leaves
        need, count = self._leaf_needs(pairs, by_leaf)
        margin = self.leaf_margin_.reshape(L, -1)
        raised = np.maximum(margin, float(self.safety) * need)
        n_raised = int(np.any(raised > margin, axis=1).sum())
        self.leaf_margin_ = raised if self.axis_margins_ else raised[:, 0]
        self.margin_source_ += (f"; {n_raised} leaves raised to hold the {int(count.sum())} excursion pairs "
                                f"inside the root (largest needed {float(need.max(initial=0.0)):.4g})")

    def _fit_and_margin_pairs(self, train, calibration):
        """The pairs the partition and the leaf models are fit on (the training pairs and those of
        ``tube_data`` inside the training states' box), and those that validate the margins (None
        without calibration data)."""
        p = train.pairs()
        held = None if calibration is None else calibration.pairs()
        self.n_tube_pairs_ = 0
        if self.tube_data is None:
            return p, held
        e = _like_train(self.tube_data, train, "tube_data").pairs()
        lo, hi = p.x.min(axis=0), p.x.max(axis=0)
        # inside the box only: the root stays the data's, and no sparse outer leaf grows from them
        # (measured: all of them, the arm's tests 13 -> 8 of 20 at >= 1 s; see the table)
        keep = np.flatnonzero(np.all((e.x >= lo) & (e.x <= hi) & (e.x_next >= lo) & (e.x_next <= hi), axis=1))
        # thinned evenly to a bounded share of the data: the fit's cost follows the user's data
        keep = keep[::max(1, int(np.ceil(keep.size / (_TUBE_PAIRS_PER_TRAIN * len(p.x)))))]
        self.n_tube_pairs_ = int(keep.size)
        return p.joined(e.subset(keep)), held

    def _model_leaf_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Every model leaf's box, its low and high corners ``(Lm, n)``: the union of its (refined) leaves
        inside the training states' box (grown by the pool, the parts beyond would widen the fit region of
        the outer leaves with the root extension: the horizontal arm at 25%, 17 of 30 tests >= 1 s; so,
        36 of 50; see the table)."""
        part = self.partition_
        n, Lm = part.lo.shape[1], int(part.model_of.max()) + 1
        inside = ~part.beyond_of
        m_lo, m_hi = np.full((Lm, n), np.inf), np.full((Lm, n), -np.inf)
        np.minimum.at(m_lo, part.model_of[inside], part.lo[inside])
        np.maximum.at(m_hi, part.model_of[inside], part.hi[inside])
        return m_lo, m_hi

    def _model_leaf_corners(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every model leaf's box's corners with the input box's (`_corner_bits`, the same pattern for
        all): ``x (Lm, C, n)``, ``u (Lm, C, m)``, their steps of ``true_step`` ``(Lm, C, n)`` and which of
        those are finite ``(Lm, C)`` (their features are built per leaf: at 6 states all at once would
        take most of a GB)."""
        m_lo, m_hi = self._model_leaf_boxes()
        n, u_box = m_lo.shape[1], self.true_step.input_box
        m = np.asarray(u_box[0]).size
        rng = np.random.default_rng((_SAMPLE_SEED + 3,))
        bits = _corner_bits(n + m, rng)
        xc, uc = _corner_pairs(m_lo, m_hi, *u_box, bits)
        x, u = xc.reshape(-1, n), uc.reshape(-1, m)
        x_next = self.true_step(x, u, rng)
        finite = np.all(np.isfinite(x_next), axis=1)
        return xc, uc, x_next.reshape(xc.shape), finite.reshape(xc.shape[:2])

    def _leaf_models(self, p, F, pool: float, ridges=(0.0,), corners=None) -> list[tuple]:
        """Per ridge in ``ridges``, per leaf: the model ``theta (L, n_feat, n)`` and its residual box
        (offsets ``(L, n)``, frames ``(L, n, n)``, half-widths ``(L, n)``), both from the training pairs
        in the leaf grown by ``pool`` x its width on every side (a model must hold in all of its leaf,
        not only where its own pairs happen to lie); the box also holds the residuals at the model
        leaf's corners where ``corners`` (`_model_leaf_corners`) are given."""
        part = self.partition_
        n = p.x.shape[1]
        leaf = part.locate(p.x)
        model_of = part.model_of
        L, Lm = part.n_leaves, int(model_of.max()) + 1
        m_lo, m_hi = self._model_leaf_boxes()
        out = [(np.zeros((Lm, F.shape[1], n)), np.zeros((Lm, n)), np.zeros((Lm, n, n)), np.zeros((Lm, n)))
               for _ in ridges]
        order = np.argsort(leaf, kind="stable")
        bounds = np.searchsorted(leaf[order], np.arange(L + 1))
        # only the leaves that hold pairs can add any (none beyond the training box: half the leaves)
        full = np.flatnonzero(np.diff(bounds) > 0)
        f_lo, f_hi = part.lo[full], part.hi[full]
        def fit_model_leaf(c: int) -> None:  # its model and residual boxes, one per ridge
            grow = pool * (m_hi[c] - m_lo[c])
            g_lo, g_hi = m_lo[c] - grow, m_hi[c] + grow
            hit = np.flatnonzero(np.all((f_lo <= g_hi) & (f_hi >= g_lo), axis=1))
            met = full[hit]
            cand = np.concatenate([order[bounds[t]:bounds[t + 1]] for t in met])
            # the pairs of the leaves inside the grown box are in it: only those of the leaves across
            # its faces are tested (in the same order: the fit's rows are every k-th of them)
            within = np.all((f_lo[hit] >= g_lo) & (f_hi[hit] <= g_hi), axis=1)
            keep = np.repeat(within, bounds[met + 1] - bounds[met])
            edge = np.flatnonzero(~keep)
            xc = p.x[cand[edge]]
            keep[edge] = np.all((xc >= g_lo) & (xc <= g_hi), axis=1)
            idx = cand[keep]
            Fi, x_next = F[idx], p.x_next[idx]  # gathered once: the largest arrays of the fit
            # the fit on at most _FIT_ROWS_PER_FEATURE x n_feat of them (evenly): it is determined long
            # before, and a grown leaf holds 2^n x its own pairs; the residual box still covers them all
            fit = slice(None, None, max(1, int(np.ceil(idx.size / (_FIT_ROWS_PER_FEATURE * F.shape[1])))))
            fits = self._ridge_fit(p.x[idx[fit]], p.u[idx[fit]], x_next[fit], Fi[fit], g_lo, g_hi, ridges)
            # the size of the terms of r = x_next - F theta, bounded by the features' largest values: no
            # copy of F nor a second product (measured: the mass chain's fit 29-36 s either way)
            f_max = np.maximum(Fi.max(axis=0, initial=0.0), -Fi.min(axis=0, initial=0.0))
            x_max = float(np.abs(x_next).max(initial=0.0))
            if corners is not None:  # the leaf's corners: their features once, for every ridge
                xc, uc, xnc, ok = (a[c] for a in corners)
                Fc, xnc = self._phi(xc[ok], uc[ok]), xnc[ok]
            for (theta, offset, frame, half), th in zip(out, fits, strict=True):
                theta[c] = th
                size = x_max + float((f_max @ np.abs(th)).max(initial=0.0))
                extra = None if corners is None else xnc - Fc @ th
                offset[c], frame[c], half[c] = _residual_box(x_next - Fi @ th, size, extra)

        # each writes its own rows: the same fit on any number of threads
        map_threads(fit_model_leaf, range(Lm), self._threads)
        return [tuple(a[model_of] for a in models) for models in out]  # per leaf: its model leaf's

    def _ridge_fit(self, x, u, x_next, F, lo, hi, ridges=(0.0,)) -> list[np.ndarray]:
        """Leaf models ``theta (n_feat, n)`` of ``x_next ~ F theta``, one per ridge in ``ridges``, from
        pairs ``x, u, x_next`` in the fit region ``[lo, hi]`` (``F``: their raw features): the step
        ``x_next - x`` fit by ridge regression on the features of the state normalised to the region
        (every feature at most 1 there; penalty ``ridge`` x the features' mean squared norm), mapped
        back to the raw features, which span the same functions. Why: a leaf's pairs can lie on a
        sliver of it (a few trajectories through a large box); least squares then extrapolates wildly
        in the directions they do not excite, and the ridge keeps those coefficients near zero (see the
        module docstring's table)."""
        n = x.shape[1]
        mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-300)
        # the normalised features are a linear map of the raw ones, Fn = F T (the same polynomials; in
        # closed form where it can: least squares on generic points was a third of this fit's time),
        # applied to the pairs (cheaper than their features)
        T = self._feature_map(mid[None], half[None], np.abs(u).max(axis=0)[None], F.shape[1])[0]
        Fn = F @ T
        energy = float(np.einsum("ij,ij->", Fn, Fn)) / Fn.shape[1]
        thetas = []
        for ridge in ridges:
            lam = float(ridge) * energy
            if lam > 0:
                theta_n = np.linalg.solve(Fn.T @ Fn + lam * np.eye(Fn.shape[1]), Fn.T @ (x_next - x))
            else:  # least squares (minimum norm where the features are collinear, e.g. a constant input;
                # LAPACK's complete orthogonal factorisation: the same solution as the SVD, 2-3x faster)
                theta_n = scipy.linalg.lstsq(Fn, x_next - x, lapack_driver="gelsy",
                                             cond=np.finfo(float).eps * max(Fn.shape))[0]
            theta = T @ theta_n
            theta[:n] += np.eye(n)  # the raw features begin with x
            thetas.append(theta)
        return thetas

    def _phi(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The leaf models' features of pairs ``x (P, n)``, ``u (P, m)``."""
        return features(x, u, self.x_degree, self.u_degree, self.x_quadratic,
                        self.x_quadratic and self._xu(x.shape[1], u.shape[1]))

    def _xu(self, n: int, m: int) -> bool:
        """``xu_quadratic`` as resolved: once by the fit; an unfitted tube (no tube data yet) here."""
        return self.xu_quadratic_ if hasattr(self, "xu_quadratic_") else self._resolved("xu_quadratic", n, m)

    def _set_margins(self, held, by_leaf=None) -> None:
        L = self.partition_.n_leaves
        self.needed_margin_ = None
        if self.margin == "auto" and held is not None:
            self.margin_, self.leaf_margin_, self.needed_margin_, n_held = self._auto_margin(held, by_leaf)
            self.margin_source_ = (f"auto: clean check on {n_held} held-out pairs (largest needed "
                                   f"{self.needed_margin_:.4g}) x {self.safety:g}; base {self.margin_:.4g}, "
                                   f"largest leaf margin {float(self.leaf_margin_.max()):.4g}")
        elif self.margin == "auto":
            self.margin_ = float(self.default_margin)
            self.leaf_margin_ = np.full(L, self.margin_)
            self.margin_source_ = "default (NOT validated: no held-out data was given to fit)"
        else:
            self.margin_ = float(self.margin)
            if not self.margin_ >= 0:
                raise ConfigError(f"margin must be >= 0 or 'auto', got {self.margin}")
            self.leaf_margin_ = np.full(L, self.margin_)
            self.margin_source_ = "user"

    def _box_size(self, held) -> float:
        """Mean over the leaves inside the training states' box of the 2-norm of their widened boxes'
        half-widths (every leaf counts alike: a prediction may cross leaves the held-out data seldom
        visit; the thin leaves beyond, several per outer leaf, would outweigh those inside)."""
        return float(np.linalg.norm(self._widened()[~self.partition_.beyond_of], axis=1).mean())

    def _widened(self) -> np.ndarray:
        """The leaves' widened residual half-widths ``(L, n)``: ``a_c (1 + 2 m_c)``, per axis of their
        frames where the margins are."""
        return _widen(self.half_, self.leaf_margin_)

    def _auto_margin(self, held, by_leaf=None):
        """Per leaf ``safety`` x the smallest margin that holds its held-out residuals, at least
        ``safety`` x the 90th percentile of those (and ``min_margin``); per axis of the leaf's frame with
        ``axis_margins``. Returns (base, per-leaf margins ``(L,)`` or ``(L, n)``, largest needed margin,
        number of held-out pairs used)."""
        need, count = self._leaf_needs(held, by_leaf)
        L = self.partition_.n_leaves
        seen = count > 0
        own = need.copy()
        # leaves beyond the training states' box (the root extension) extrapolate: their needs are not
        # those of the leaves inside, and neither smooth nor set the margins there
        beyond = self.partition_.beyond_of
        q = float(self.smooth)
        if q > 0:  # a leaf needs at least the q-quantile of what its neighbours need (alike tails)
            need = _smoothed(self.partition_, need, seen, q)
        safety, floor = float(self.safety), float(self.min_margin)
        judged = count >= int(self.reliable)

        def base_of(kind):
            """The base for leaves of a kind with few held-out pairs: the 90th percentile of the own needs
            of the leaves of that kind with many (the better estimate of what a leaf needs), else of
            all of that kind with any."""
            pool_of = judged & kind if (judged & kind).sum() >= 10 else seen & kind
            return (np.maximum(floor, safety * np.quantile(own[pool_of], 0.9, axis=0)) if pool_of.any()
                    else np.full(need.shape[1], floor))

        base = base_of(~beyond)
        if not seen.all():
            logger.info("%d of %d leaves have no held-out pair: they get the base margin",
                        int((~seen).sum()), L)
        # every leaf gets at least the base (measured without it for the judged leaves: 2-3x the check
        # violations, see the table)
        margin = np.maximum(base, safety * need)
        # a leaf beyond extrapolates its model leaf's fit: at least the margin of that model leaf's
        # leaves inside the training box (what it had before the extension was cut off as leaves of
        # its own; not the other leaves beyond: the far bands would set the near ones), and the base
        # of its band (below)
        if beyond.any():
            model_of = self.partition_.model_of
            group = np.zeros((int(model_of.max()) + 1, margin.shape[1]))
            np.maximum.at(group, model_of[~beyond], margin[~beyond])
            shared = beyond & ~self.own_model_  # a leaf with its own model does not extrapolate one
            margin[shared] = np.maximum(margin[shared], group[model_of[shared]])
            # the base per band, and at least the nearer bands' (the further, the worse a model
            # extrapolates; a band no held-out pair reaches takes the nearer ones')
            band, outward = self.partition_.band_of, np.zeros(margin.shape[1])
            for b in np.unique(band[beyond]):
                kind = beyond & (band == b)
                outward = np.maximum(outward, base_of(kind))
                margin[kind] = np.maximum(margin[kind], outward)
        if not self.axis_margins_:
            margin = margin[:, 0]
        return float(base.min()), margin, float(need.max()), int(count.sum())

    def _leaf_needs(self, pairs, by_leaf=None):
        """Per leaf the smallest margin that holds the residuals of ``pairs`` in it, ``(L, n)`` with
        ``axis_margins`` (per axis of its frame) else ``(L, 1)``, and how many of them it holds ``(L,)``
        (pairs outside the root count nowhere)."""
        leaf, y = self._scaled_residuals(pairs.x, pairs.u, pairs.x_next, self.half_, by_leaf)
        ok = leaf >= 0
        # |y_i| <= (1 + 2 m) a_i  <=>  m >= (|y_i| / a_i - 1) / 2
        excess = np.abs(y[ok]) if self.axis_margins_ else np.abs(y[ok]).max(axis=1, keepdims=True)
        L = self.partition_.n_leaves
        need = np.zeros((L, excess.shape[1]))
        np.maximum.at(need, leaf[ok], np.maximum((excess - 1.0) / 2.0, 0.0))
        return need, np.bincount(leaf[ok], minlength=L)

    def _by_leaf(self, x, u):
        """Pairs ``x (P, n)``, ``u (P, m)`` grouped by leaf: the leaf of every pair ``(P,)`` (-1 outside
        the root), the rows inside sorted by leaf, their features and every leaf's slice of them."""
        leaf = self.partition_.locate(x)
        rows = np.flatnonzero(leaf >= 0)
        rows = rows[np.argsort(leaf[rows], kind="stable")]
        cuts = np.searchsorted(leaf[rows], np.arange(self.partition_.n_leaves + 1))
        return leaf, rows, self._phi(x[rows], u[rows]), cuts

    def _scaled_residuals(self, x, u, x_next, half, by_leaf=None, offset=None, frame=None):
        """Leaf of every pair and its residual in the leaf's frame, relative to the centre and divided
        by ``half (L, n)``: ``(P,)``, ``(P, n)`` (rows of pairs outside the root are NaN). ``by_leaf``:
        `_by_leaf` of ``x, u``, where it is at hand; ``offset``, ``frame``: the boxes' (the leaves' own
        where None)."""
        leaf, rows, F, cuts = self._by_leaf(x, u) if by_leaf is None else by_leaf
        offset = self.offset_ if offset is None else offset
        frame = self.frame_ if frame is None else frame
        y = np.full(x.shape, np.nan)
        # per leaf, not by gathering theta_ per pair: (pairs, features, n) would not fit in memory
        for c in np.flatnonzero(np.diff(cuts)):
            a, b = cuts[c], cuts[c + 1]
            r = x_next[rows[a:b]] - F[a:b] @ self.theta_[c] - offset[c]
            y[rows[a:b]] = (r @ frame[c]) / half[c]
        return leaf, y

    def _prepare(self) -> None:
        """Per-leaf maps are built per input at propagation; here the widened half-widths and the
        quadratic forms."""
        self.widened_ = self._widened()
        self.corner_widened_ = tuple(_widen(t[2], t[3]) for t in self.corner_tables_)
        n, m = self.n_states_, self.n_inputs_
        self._n_linear = n * (1 + m * int(self.x_degree)) + m * int(self.u_degree) + 1
        n_pairs = n * (n + 1) // 2
        quad = self.theta_[:, self._n_linear:self._n_linear + n_pairs]
        self.quad_ = _quadratic_forms(quad, n) if self.x_quadratic else None
        # with xu_quadratic the forms depend on the input: H(u) = H_0 + sum_k u_k H_k (`_quad_at`); the
        # forms are linear in their coefficients, so the H_k are built once here, (L, n, n, n, m)
        self.quad_u_ = None
        if self.x_quadratic and self.xu_quadratic_:
            coef = self.theta_[:, self._n_linear + n_pairs:].reshape(-1, n_pairs, m, n)
            self.quad_u_ = np.stack([_quadratic_forms(coef[:, :, k], n) for k in range(m)], axis=-1)
        self._fp = None

    def _quad_at(self, u_k: np.ndarray, leaves: np.ndarray) -> np.ndarray | None:
        """The quadratic forms ``(len(leaves), n, n, n)`` of the leaves ``leaves`` at the input ``u_k
        (m,)`` (None: affine models)."""
        if self.quad_ is None:
            return None
        return self.quad_[leaves] if self.quad_u_ is None else self.quad_[leaves] + self.quad_u_[leaves] @ u_k

    def _check(self):
        if not hasattr(self, "theta_"):
            raise NotFittedError("this KDReachTube is not fitted yet; call fit(model, train, calibration)")

    # --- propagation -------------------------------------------------------------------------------

    def reach_boxes(self, x0: np.ndarray, u: np.ndarray, x0_set: Box | None = None):
        """Reach sets as unions of boxes, one per leaf: per step k = 0.. a tuple ``(leaf (K,), lo (K, n),
        hi (K, n))`` until propagation stops, and the stop message (None if it ran all ``T`` steps).
        ``u (T, m)``; cached per process."""
        self._check()
        n = self.n_states_
        u = np.asarray(u, dtype=float)
        lo, hi = self._initial_box(x0, x0_set)
        key = self._propagation_key(x0, u, x0_set)
        hit = _CACHE.get(key)
        if hit is not None:
            return hit
        out, message = [], None
        boxes = self._distribute(lo[None], hi[None])
        every = max(1, int(self.rebox_every))
        T = u.shape[0]
        tables = self._table_of(u)
        k = 0
        while boxes is not None:
            # a period: the boxes become zonotopes and are mapped, each with the model of the leaf of
            # its centre and the differences to the other leaves it meets, for `every` steps, or until
            # the pieces meet more than `max_pairs` leaves in all (then they are re-boxed early: the
            # cost of a step is proportional to that number)
            _, b_lo, b_hi = boxes
            c = (b_lo + b_hi) / 2
            G = np.einsum("ki,ij->kij", (b_hi - b_lo) / 2, np.eye(n))
            for j in range(every):
                r = np.abs(G).sum(axis=2)
                if j and not self._inside_root(c - r, c + r):
                    boxes = None
                    break
                if k == T:
                    out.append((c - r, c + r))
                    break
                pairs = self.partition_.overlapping_many(c - r, c + r)
                if j and pairs[0].size > int(self.max_pairs):
                    break
                out.append((c - r, c + r))
                c, G = self._step(c, G, c - r, c + r, u[k], pairs, self._table(tables[k]))
                k += 1
            if boxes is None or k == T and len(out) == T + 1:
                break
            r = np.abs(G).sum(axis=2)
            boxes = self._distribute(c - r, c + r)
            if boxes is not None and boxes[0].size > int(self.max_leaves_met):
                message = (f"propagation stopped at step {k}: the reach set meets more than "
                           f"max_leaves_met={self.max_leaves_met} leaves")
                break
        if len(out) < T + 1 and message is None:
            message = (f"the reach set leaves the data's bounding box at step {len(out)} "
                       f"(t = {len(out) * self.dt_:.3g} s): no bound from there on")
        result = (out, message)
        _CACHE.put(key, result)
        return result

    def propagate(self, x0, u, x0_set=None):
        return self.reach_boxes(x0, u, x0_set)

    def _initial_box(self, x0, x0_set) -> tuple[np.ndarray, np.ndarray]:
        if x0_set is None:
            x0 = np.asarray(x0, dtype=float).reshape(self.n_states_)
            return x0.copy(), x0.copy()
        box = check_box(x0_set, self.n_states_)
        return box.lower, box.upper

    def _propagation_key(self, x0, u, x0_set=None) -> tuple:
        lo, hi = self._initial_box(x0, x0_set)
        u = np.asarray(u, dtype=float)
        return (self._fingerprint(), lo.tobytes(), hi.tobytes(), u.tobytes(), u.shape)

    def _inside_root(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        part = self.partition_
        return not (np.any(lo < part.root_lo) or np.any(hi > part.root_hi))

    def _step(self, c, G, lo, hi, u_k, pairs, table):
        """One step of the module docstring's recursion for every piece: zonotopes ``c (K, n)``,
        ``G (K, n, p)`` with bounding boxes ``[lo, hi] (K, n)`` meeting the leaves ``pairs`` (from
        `KDPartition.overlapping_many`), with the leaves' residual boxes ``table`` (`_table`) at
        ``u_k``; returns ``(K, n)``, ``(K, n, q)``."""
        offset, frame, widened = table
        part = self.partition_
        n = self.n_states_
        ki, li = pairs
        K = c.shape[0]
        starts = np.searchsorted(ki, np.arange(K))  # every piece lies in the root: it meets a leaf
        ref = part.locate(c)
        ref = np.where(ref >= 0, ref, li[starts])  # a centre outside the root by rounding
        # the leaves' maps at u_k, only of the leaves met (a few of the L): M (., n, n), v (., n), H
        met = np.unique(np.concatenate([li, ref]))
        M_met, v_met = _affine(self.theta_[met, :self._n_linear], u_k, n, self.n_inputs_, self.x_degree,
                               self.u_degree)
        H_met = self._quad_at(u_k, met)  # (., n, n, n) or None
        at_li, at_ref = np.searchsorted(met, li), np.searchsorted(met, ref)
        Q = frame[ref]  # (K, n, n)
        QpT = np.swapaxes(Q, 1, 2)[ki]
        # (f_t - f_ref)(x) in the frame Q over x in [lo, hi] n leaf_t (expanded at the box's middle)
        # and over the zonotope (expanded at its centre), per pair; the tighter of the two is kept
        dM, dv = M_met[at_li] - M_met[at_ref][ki], v_met[at_li] - v_met[at_ref][ki]
        dH = None if H_met is None else H_met[at_li] - H_met[at_ref][ki]
        b_lo, b_hi = np.maximum(lo[ki], part.lo[li]), np.minimum(hi[ki], part.hi[li])
        r = np.abs(G).sum(axis=2)
        box_mid, box_half = _frame_bound(QpT, dM, dv, dH, (b_lo + b_hi) / 2, None, (b_hi - b_lo) / 2)
        zono_mid, zono_half = _frame_bound(QpT, dM, dv, dH, c[ki], G[ki], r[ki])
        w_mid = _mv(QpT, offset[li])
        w_half = _mv(np.abs(np.matmul(QpT, frame[li])), widened[li])
        p_lo = np.minimum.reduceat(np.maximum(box_mid - box_half, zono_mid - zono_half) + w_mid - w_half,
                                   starts, axis=0)
        p_hi = np.maximum.reduceat(np.minimum(box_mid + box_half, zono_mid + zono_half) + w_mid + w_half,
                                   starts, axis=0)
        QT = np.swapaxes(Q, 1, 2)
        # f_ref on the piece: f_ref(c) + J_ref(c) G xi exactly, plus (quadratic models) the remainder
        # (G xi)^T H (G xi), bounded in the frame Q and added to the box
        H_ref = None if H_met is None else H_met[at_ref]
        c_new, J = _value_jacobian(M_met[at_ref], v_met[at_ref], H_ref, c)
        if H_ref is not None:
            q_lo, q_hi = _quadratic_bounds(_rotate(QT, H_ref), G, r)
            p_lo, p_hi = p_lo + q_lo, p_hi + q_hi
        c_new = c_new + _mv(Q, (p_lo + p_hi) / 2)
        G_new = np.concatenate([np.matmul(J, G), Q * ((p_hi - p_lo) / 2)[:, None, :]], axis=2)
        return c_new, reduce_generators(G_new, int(self.order) * n)

    def _distribute(self, lo: np.ndarray, hi: np.ndarray):
        """The union of boxes ``[lo, hi] (K, n)`` cut into leaves and re-boxed per leaf: ``(leaf, lo,
        hi)`` (it contains the union), or None when a box leaves the root."""
        part = self.partition_
        if np.any(lo < part.root_lo) or np.any(hi > part.root_hi):
            return None
        ki, li = part.overlapping_many(lo, hi)
        L, n = part.n_leaves, lo.shape[1]
        new_lo, new_hi = np.full((L, n), np.inf), np.full((L, n), -np.inf)
        np.minimum.at(new_lo, li, np.maximum(lo[ki], part.lo[li]))
        np.maximum.at(new_hi, li, np.minimum(hi[ki], part.hi[li]))
        leaf = np.unique(li)
        return leaf, new_lo[leaf], new_hi[leaf]

    def _fingerprint(self) -> str:
        if getattr(self, "_fp", None) is None:
            h = hashlib.sha1()
            for a in (self.theta_, self.offset_, self.frame_, self.widened_, self.partition_.lo,
                      self.partition_.hi, self.corner_u_, *(a for t in self.corner_tables_ for a in t[:2]),
                      *self.corner_widened_,
                      np.array([float(self.rebox_every), float(self.order), float(self.max_pairs),
                                float(self.max_leaves_met)])):
                h.update(np.ascontiguousarray(a).tobytes())
            self._fp = h.hexdigest()
        return self._fp

    def radius(self, model, x0, u, rollout, x0_set: Box | None = None) -> TubeRadius:
        """Sound bound on the farthest point of the reach set from ``rollout.x`` at every step,
        ``(T+1,)`` (inf once propagation stopped). ``x0_set``: a Box of possible true initial states."""
        self._check()
        u = np.asarray(u, dtype=float)
        x_hat = np.asarray(rollout.x, dtype=float)
        T = u.shape[0]
        if x_hat.shape != (T + 1, self.n_states_):
            raise DimensionError(f"rollout.x must be ({T + 1}, {self.n_states_}), got {x_hat.shape}")
        radius = np.full(T + 1, np.inf)
        sets, message = self.reach_boxes(x0, u, x0_set)
        for k, (lo, hi) in enumerate(sets):
            # farthest point of a box from x_hat is a corner: exact for the union
            far = np.maximum(np.abs(lo - x_hat[k]), np.abs(hi - x_hat[k]))
            radius[k] = float(np.sqrt((far**2).sum(axis=1)).max())
        warnings = [message] if message else []
        if self.margin_source_.startswith("default"):
            warnings.append("margin not validated on held-out data")
        return TubeRadius(radius=radius, method=self.name, guarantee=SOUND,
                          assumption=self.assumption, warnings=tuple(warnings))

    @property
    def assumption(self) -> str:
        return _assumption(getattr(self, "margin_", float(self.min_margin)), self.x_quadratic,
                           self.axis_margins_ if hasattr(self, "axis_margins_")
                           else self._resolved("axis_margins"), len(getattr(self, "corner_tables_", ())))

    # --- assumption check --------------------------------------------------------------------------

    def check_assumption(self, model, x_true: np.ndarray, u: np.ndarray) -> AssumptionCheck:
        """Exact check along ``x_true (T+1, n)``, ``u (T, m)``: every residual of the visited leaf's
        model must lie in its widened box. Steps outside the root box are counted as unchecked."""
        self._check()
        x_true = np.asarray(x_true, dtype=float)
        u = np.asarray(u, dtype=float)
        tables = self._table_of(u)
        leaf, y = np.full(u.shape[0], -1), np.full((u.shape[0], self.n_states_), np.nan)
        for j in np.unique(tables):  # every step with the boxes of its input (`_table_of`)
            at = np.flatnonzero(tables == j)
            offset, frame, widened = self._table(int(j))
            leaf[at], y[at] = self._scaled_residuals(x_true[at], u[at], x_true[at + 1], widened,
                                                     offset=offset, frame=frame)
        ok = leaf >= 0
        bad = np.zeros_like(ok)
        bad[ok] = np.abs(y[ok]).max(axis=1) > 1.0 + 1e-12
        first = int(np.flatnonzero(bad)[0]) if bad.any() else None
        return AssumptionCheck(self.name, int(ok.sum()), int(bad.sum()), first, int((~ok).sum()), True,
                               "residual of the visited leaf's model inside its widened box (exact)",
                               first_unchecked=int(np.flatnonzero(~ok)[0]) if (~ok).any() else None)

    # --- serialisation ------------------------------------------------------------------------------

    def state(self):
        self._check()
        # the "auto" options as they were resolved: a restored tube has no tube_data to resolve them by
        meta = {"name": self.name, **{k: getattr(self, k) for k in _OPTIONS},
                "xu_quadratic": self.xu_quadratic_, "axis_margins": self.axis_margins_,
                "beyond_models": self.beyond_models_,
                "root_extension": self.root_extension_, "root_slack": self.root_slack_,
                "n_tube_pairs": self.n_tube_pairs_, "n_leaf_samples": self.n_leaf_samples_,
                "n_beyond_samples": self.n_beyond_samples_, "n_states": self.n_states_,
                "n_inputs": self.n_inputs_, "dt": self.dt_,
                "n_leaves": int(self.partition_.n_leaves), "pool_value": float(self.pool_),
                "ridge_value": float(self.ridge_),
                "margin_value": self.margin_, "margin_source": self.margin_source_,
                "needed_margin": self.needed_margin_, "fit_time_s": self.fit_time_s_,
                "assumption": self.assumption}
        arrays = {"theta": self.theta_, "offset": self.offset_, "frame": self.frame_, "half": self.half_,
                  "leaf_margin": self.leaf_margin_, "own_model": self.own_model_.astype(float)}
        if len(self.corner_tables_):
            arrays["corner_u"] = self.corner_u_
            arrays["corner_input_box"] = np.array(self.corner_input_box_)
            for i, k in enumerate(("offset", "frame", "half", "margin")):
                arrays[f"corner_{k}"] = np.stack([t[i] for t in self.corner_tables_])
        arrays.update({f"partition_{k}": v for k, v in self.partition_.arrays().items()})
        return meta, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        # options added later: their defaults, except the model's form (older tubes are affine in x), the
        # margins (one per leaf), the root (the training box) and the leaf samples (none)
        obj = cls(**{"x_quadratic": False, "ridge": 0.0, "axis_margins": False, "root_extension": 0.0,
                     "leaf_samples": 0.0, "beyond_models": False, "root_slack": 0.0, "leaf_corners": False,
                     "corner_inputs": False,
                     **{k: meta[k] for k in _OPTIONS if k in meta}})
        obj.xu_quadratic_, obj.axis_margins_ = obj._resolved("xu_quadratic"), obj._resolved("axis_margins")
        obj.beyond_models_ = bool(obj.beyond_models)
        obj.root_extension_, obj.root_slack_ = obj._root_extension(), obj._root_slack()
        obj.n_tube_pairs_ = int(meta.get("n_tube_pairs", 0))
        obj.n_leaf_samples_ = int(meta.get("n_leaf_samples", 0))
        obj.n_beyond_samples_ = int(meta.get("n_beyond_samples", 0))
        obj.n_states_, obj.n_inputs_ = int(meta["n_states"]), int(meta["n_inputs"])
        obj.dt_, obj.pool_ = float(meta["dt"]), float(meta["pool_value"])
        obj.ridge_ = float(meta.get("ridge_value", 0.0))  # least squares before the ridge
        obj.margin_, obj.margin_source_ = float(meta["margin_value"]), meta["margin_source"]
        obj.needed_margin_, obj.fit_time_s_ = meta["needed_margin"], float(meta["fit_time_s"])
        for k in ("theta", "offset", "frame", "half", "leaf_margin"):
            setattr(obj, f"{k}_", np.asarray(arrays[k], dtype=float))
        obj.partition_ = KDPartition.from_arrays(
            {k[len("partition_"):]: v for k, v in arrays.items() if k.startswith("partition_")})
        # which leaves have models of their own (none in tubes saved before `beyond_models`)
        own = arrays.get("own_model")
        obj.own_model_ = (np.zeros(obj.partition_.n_leaves, dtype=bool) if own is None
                          else np.asarray(own) > 0)
        # the corner inputs' tables (none in tubes saved before `corner_inputs`)
        obj.corner_u_, obj.corner_tables_ = np.zeros((0, obj.n_inputs_)), ()
        if "corner_u" in arrays:
            obj.corner_u_ = np.asarray(arrays["corner_u"], dtype=float)
            box = np.asarray(arrays["corner_input_box"], dtype=float)
            obj.corner_input_box_ = (box[0], box[1])
            obj.corner_tables_ = tuple(zip(*(np.asarray(arrays[f"corner_{k}"], dtype=float)
                                             for k in ("offset", "frame", "half", "margin")), strict=True))
        obj._prepare()
        return obj


_OPTIONS = ("min_train", "min_held", "margin", "safety", "min_margin", "default_margin", "rebox_every",
            "order", "reliable", "smooth", "pool", "x_degree", "u_degree", "x_quadratic", "max_leaves_met",
            "max_pairs", "ridge", "train_per_feature", "xu_quadratic", "refine_held",
            "axis_margins", "root_extension", "leaf_samples", "beyond_models", "root_slack", "leaf_corners",
            "corner_inputs")


def _affine(theta: np.ndarray, u: np.ndarray, n: int, m: int, x_degree: int, u_degree: int):
    """``x+ = M_c x + v_c`` of leaf models ``theta (L, n_feat, n)`` at input ``u (m,)``: ``M (L, n, n)``,
    ``v (L, n)`` (the feature layout of `koopman_uq.tubes.reach.features`)."""
    M = np.transpose(theta[:, :n], (0, 2, 1)).copy()
    o = n
    for j in range(1, int(x_degree) + 1):
        blk = theta[:, o:o + n * m].reshape(-1, n, m, n)  # feature x_a u_i^j -> row a*m + i
        M += np.einsum("caib,i->cba", blk, u**j)
        o += n * m
    v = theta[:, -1].copy()
    for j in range(1, int(u_degree) + 1):
        v += np.einsum("cib,i->cb", theta[:, o:o + m], u**j)
        o += m
    return M, v


def _corner_bits(d: int, rng) -> np.ndarray:
    """``(C, d)`` corners of a ``d``-dimensional box, 1 = its upper face: all ``2^d`` of them, or
    `_MAX_CORNERS` distinct ones drawn from them where there are more (beyond int64's codes, bit by
    bit: one may then come twice)."""
    if d > 62:
        return rng.integers(0, 2, (_MAX_CORNERS, d))
    codes = (np.arange(2**d) if 2**d <= _MAX_CORNERS
             else np.sort(rng.choice(2**d, _MAX_CORNERS, replace=False)))
    return (codes[:, None] >> np.arange(d)) & 1


def _corner_pairs(lo: np.ndarray, hi: np.ndarray, u_lo, u_hi,
                  bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The corners ``bits (C, n + m)`` (`_corner_bits`) of the boxes ``[lo, hi] (B, n)`` with those of
    the input box ``[u_lo, u_hi]``: ``x (B, C, n)``, ``u (B, C, m)``."""
    n, u_lo, u_hi = lo.shape[1], np.asarray(u_lo, dtype=float), np.asarray(u_hi, dtype=float)
    x = np.where(bits[None, :, :n] > 0, hi[:, None, :], lo[:, None, :])
    u = np.broadcast_to(np.where(bits[:, n:] > 0, u_hi, u_lo), (lo.shape[0], bits.shape[0], u_lo.size))
    return x, np.array(u)


def _at_input(u: np.ndarray, corner: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray) -> np.ndarray:
    """Which inputs ``u (P, m)`` are the input box's corner ``corner (m,)`` (to `_CORNER_ATOL` of the
    box's width: a square wave's values, rounded)."""
    tol = _CORNER_ATOL * np.maximum(np.asarray(u_hi) - np.asarray(u_lo), 1e-300)
    return np.all(np.abs(np.asarray(u) - corner) <= tol, axis=-1)


def _widen(half: np.ndarray, margin: np.ndarray) -> np.ndarray:
    """Residual half-widths ``half (L, n)`` widened by the margins ``(L,)`` or ``(L, n)``: ``a_c (1 + 2
    m_c)``, per axis where the margins are."""
    return half * (1.0 + 2.0 * margin.reshape(margin.shape[0], -1))


def _smoothed(partition, need: np.ndarray, seen: np.ndarray, q: float) -> np.ndarray:
    """The leaves' needed margins ``need (L, k)`` raised to the q-quantile of those of the leaves with
    held-out pairs (``seen``) that touch them; a leaf beyond the training box is raised by any such
    neighbour, a leaf inside only by those inside."""
    beyond = partition.beyond_of
    i, j = partition.touching()
    keep = seen[j] & (beyond[i] | ~beyond[j])
    i, j = i[keep], j[keep]
    around = [_grouped_quantile(i, need[j, a], q, partition.n_leaves) for a in range(need.shape[1])]
    return np.maximum(need, np.stack(around, axis=1))


def _grouped_quantile(group: np.ndarray, values: np.ndarray, q: float, n_groups: int) -> np.ndarray:
    """Per group ``g < n_groups`` the q-quantile of ``values[group == g]`` (0 where a group has none):
    numpy's default ("linear") quantile, to the bit, of each group's values at once."""
    order = np.lexsort((values, group))
    v, count = values[order], np.bincount(group, minlength=n_groups)
    start = np.cumsum(count) - count
    out = np.zeros(n_groups)
    has = count > 0
    virtual = (count[has] - 1) * q
    prev = np.floor(virtual).astype(np.int64)
    a = v[start[has] + prev]
    b = v[start[has] + np.minimum(prev + 1, count[has] - 1)]
    t, diff = virtual - prev, b - a
    out[has] = np.where(t >= 0.5, b - diff * (1 - t), a + diff * t)
    return out


def _quadratic_forms(theta_q: np.ndarray, n: int) -> np.ndarray:
    """Symmetric forms ``H (L, n_out, n, n)`` with ``x^T H_o x = sum_{i<=j} theta_q[(i, j), o] x_i x_j``
    from the coefficients ``theta_q (L, n (n + 1) / 2, n_out)`` of the products in
    `koopman_uq.tubes.reach.features` (``numpy.triu_indices`` order)."""
    i, j = np.triu_indices(n)
    H = np.zeros((theta_q.shape[0], theta_q.shape[2], n, n))
    coef = np.transpose(theta_q, (0, 2, 1))  # (L, n_out, pairs)
    half = np.where(i == j, 1.0, 0.5)
    H[:, :, i, j] += coef * half
    H[:, :, j, i] += coef * np.where(i == j, 0.0, 0.5)
    return H


def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product ``A (..., a, b) @ x (..., b)``."""
    return np.matmul(A, x[..., None])[..., 0]


def _rotate(QT: np.ndarray, H: np.ndarray) -> np.ndarray:
    """The quadratic forms of ``Q^T g`` from those of ``g``: ``H'_a = sum_o Q_oa H_o``; ``QT (P, n, n)``,
    ``H (P, n, n, n)`` (output, row, column)."""
    return np.einsum("pao,poij->paij", QT, H)


def _value_jacobian(M, v, H, z):
    """Value ``(P, n)`` and Jacobian ``(P, n, n)`` at ``z (P, n)`` of ``g(x) = M x + v (+ x^T H_o x)``."""
    if H is None:
        return _mv(M, z) + v, M
    Hz = np.matmul(H, z[:, None, :, None])[..., 0]  # (P, n_out, n): H_o z
    return _mv(M, z) + v + np.einsum("poi,pi->po", Hz, z), M + 2.0 * Hz


def _quadratic_range(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``(..., )`` on ``xi^T S xi`` over ``xi in [-1, 1]^p`` for symmetric ``S (..., p, p)``:
    the diagonal terms lie in ``[min(S_ii, 0), max(S_ii, 0)]`` (``xi_i^2 in [0, 1]``), every other in
    ``[-|S_ij|, |S_ij|]``. Sound (interval arithmetic), exact for a diagonal S."""
    diag = np.diagonal(S, axis1=-2, axis2=-1)
    off = np.abs(S).sum(axis=(-2, -1)) - np.abs(diag).sum(axis=-1)
    return np.minimum(diag, 0.0).sum(axis=-1) - off, np.maximum(diag, 0.0).sum(axis=-1) + off


def _quadratic_bounds(H: np.ndarray, E: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``(P, n_out)`` on ``y^T H_a y`` over the zonotope ``y = E xi`` (``E (P, n, p)``, ``xi in
    [-1, 1]^p``) inside the box ``|y| <= h (P, n)``, for symmetric ``H (P, n_out, n, n)``: the tightest
    of three sound bounds, interval arithmetic (`_quadratic_range`) on the form over the box and on
    ``E^T H E`` over the cube, and the bound along the eigenvectors of ``H_a`` (``y^T H_a y = sum_i l_i
    (v_i^T y)^2`` with ``|v_i^T y| <= ||v_i^T E||_1``, exactly the set's extent along ``v_i``), which
    interval arithmetic overestimates on off-diagonal forms."""
    lo, hi = _quadratic_range(H * h[:, None, :, None] * h[:, None, None, :])
    S = np.matmul(np.matmul(np.swapaxes(E, 1, 2)[:, None], H), E[:, None])  # (P, n_out, p, p)
    s_lo, s_hi = _quadratic_range(S)
    w, V = np.linalg.eigh(H)  # (P, n_out, n), columns of V (P, n_out, n, n) the eigenvectors
    extent = np.abs(np.matmul(np.swapaxes(V, -1, -2), E[:, None])).sum(axis=-1)  # (P, n_out, n)
    e2 = extent * extent
    e_lo, e_hi = (np.minimum(w, 0.0) * e2).sum(axis=-1), (np.maximum(w, 0.0) * e2).sum(axis=-1)
    return np.maximum(np.maximum(lo, s_lo), e_lo), np.minimum(np.minimum(hi, s_hi), e_hi)


def _frame_bound(QT, M, v, H, z, E, h):
    """Middle and half-width ``(P, n)`` of a box holding ``Q^T g(x)``, ``g(x) = M x + v (+ x^T H_o x)``,
    over ``x = z + E xi`` (``E (P, n, p)``, ``xi in [-1, 1]^p``; None: the box ``|x - z| <= h``), which
    lies in the box ``|x - z| <= h (P, n)``: the value and Jacobian at ``z`` exactly, the quadratic
    remainder ``(x - z)^T H (x - z)`` by `_quadratic_range` over that box."""
    value, J = _value_jacobian(M, v, H, z)
    QJ = np.matmul(QT, J)
    mid = _mv(QT, value)
    half = _mv(np.abs(QJ), h) if E is None else np.abs(np.matmul(QJ, E)).sum(axis=2)
    if H is not None:
        q_lo, q_hi = _quadratic_range(_rotate(QT, H) * h[:, None, :, None] * h[:, None, None, :])
        mid = mid + (q_lo + q_hi) / 2
        half = half + (q_hi - q_lo) / 2
    return mid, half


def _residual_box(r: np.ndarray, size: float, extra: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The oriented box of residuals ``r (P, n)`` and ``extra (E, n)``: offset ``(n,)``, frame ``(n, n)``
    (the principal axes of ``r``: a few extreme ``extra`` would turn it toward themselves) and
    half-widths ``(n,)``, at least `_REL_FLOOR` of the largest and `_ROUND_FLOOR` x ``size`` (the size of
    the residual's terms)."""
    frame = _principal_axes(r)
    y = r @ frame if extra is None else np.concatenate([r, extra]) @ frame
    lo, hi = y.min(axis=0), y.max(axis=0)
    half = np.maximum((hi - lo) / 2, max(_REL_FLOOR * float((hi - lo).max()) / 2, _ROUND_FLOOR * size,
                                         1e-300))
    return frame @ ((lo + hi) / 2), frame, half


def _principal_axes(r: np.ndarray) -> np.ndarray:
    """Orthonormal ``(n, n)`` principal axes (columns) of the residuals ``r (P, n)``; the identity when
    they are too few to orient. Any orthonormal frame is sound; this one makes the box tight."""
    n = r.shape[1]
    if r.shape[0] <= n:
        return np.eye(n)
    _, _, Vt = np.linalg.svd(r - r.mean(axis=0), full_matrices=False)
    return Vt.T
