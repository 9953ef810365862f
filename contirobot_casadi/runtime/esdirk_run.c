/* The adaptive chunk driver of a compiled closed loop: ESDIRK3(2)4L[2]SA with
 * step-size control, many log samples in one C call.
 *
 * Shipped with contirobot_casadi and compiled into the closed-loop libraries of
 * method "esdirk3".  The generator prepends the defines of loop_run.c
 * (CR_PREFIX, CR_NS, CR_NQ, CR_NZ, CR_NX, CR_NT), the tableau (CR_ESD_*,
 * from contirobot_casadi.integrators, the one source of its numbers) and
 * driver_prelude.c (shared with loop_run.c); the rest is plain C99.  It calls three generated functions:
 *
 *   loop_rhs(t, s, P) -> sdot
 *   loop_jacobian(t, s, P) -> (sdot, J)      J = d sdot / ds, dense, column-major
 *   loop_outputs(t, s, P) -> (x, x_d, f_ext, tau[, f, tau_c])
 *
 * Method (Kennedy & Carpenter's L-stable, stiffly accurate ESDIRK, order 3 with
 * an embedded order 2): the first stage is explicit (the previous step's last
 * slope, first same as last), stages 2..4 are solved by simplified Newton on
 * W = I - h gamma J with J kept across steps and W factorised by dense LU with
 * partial pivoting.  J is re-evaluated when Newton fails with a stale J, after
 * a breakpoint and every jac_age_max steps; W is refactorised when h changes.
 * The error estimate is filtered through W^-1 (Hairer's stiff filter) and
 * measured in the weighted RMS norm, weights atol + rtol max(|y_n|, |y_n+1|).
 * Steps never cross a breakpoint (wall switch times: the right-hand side
 * jumps there) nor the chunk's last sample; log samples in between are cubic
 * Hermite interpolants from the step's end values and slopes.  The first step
 * after a breakpoint (in the same call or at the start of the next) is sized
 * afresh from the new slope (one more rhs): the last segment's long steps would
 * step over the new transient, whose error the W^-1 filter then underestimates.
 *
 * Re-entrant: no global or static mutable state, no allocation; every call
 * works in the arrays its caller passes.
 */
CR_DECLARE(loop_rhs)
CR_DECLARE(loop_jacobian)

/* Own doubles at the start of w: y, y_new, 4 slopes, z, base, dz, f, e, wt, y_out
   (13 CR_NS), then J and LU (CR_NS^2 each).  Own integers after CASADI's iw: pivots. */
#define CR_ADA_W (13 * CR_NS + 2 * CR_NS * CR_NS)

/* opts[] entries */
#define CR_OPT_RTOL 0
#define CR_OPT_ATOL 1
#define CR_OPT_HMAX 2
#define CR_OPT_BOUND 3
#define CR_OPT_KAPPA 4
#define CR_OPT_JAC_AGE 5
#define CR_OPT_MAXIT 6
#define CR_OPT_PREDICT 7
#define CR_OPT_ABORT 8
#define CR_OPT_GROW 9
#define CR_OPT_HOLD 10
#define CR_OPT_LOG_STOPS 11
#define CR_OPT_SHRINK 12
#define CR_OPT_MAX_STEPS 13
/* stats[] entries (0..5 accumulated, 6 set) */
#define CR_ST_ACCEPTED 0
#define CR_ST_REJECTED 1
#define CR_ST_NEWTON_FAIL 2
#define CR_ST_RHS 3
#define CR_ST_JAC 4
#define CR_ST_LU 5
#define CR_ST_STATUS 6

int CR(loop_run_adaptive_work)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                               casadi_int* sz_w) {
  casadi_int sz[4] = {3, 6, 0, 0};
  cr_max(CR(loop_rhs_work), sz);
  cr_max(CR(loop_jacobian_work), sz);
  cr_max(CR(loop_outputs_work), sz);
  *sz_arg = sz[0];
  *sz_res = sz[1];
  *sz_iw = sz[2] + CR_NS;
  *sz_w = sz[3] + CR_ADA_W;
  return 0;
}

/* LU with partial pivoting of the row-major n x n matrix a, in place.  0, or 1 if singular. */
static int cr_lu(casadi_real* a, casadi_int* piv) {
  casadi_int i, j, k, p;
  for (k = 0; k < CR_NS; ++k) {
    casadi_real big = fabs(a[k * CR_NS + k]);
    p = k;
    for (i = k + 1; i < CR_NS; ++i)
      if (fabs(a[i * CR_NS + k]) > big) { big = fabs(a[i * CR_NS + k]); p = i; }
    piv[k] = p;
    if (!(big > 0) || !isfinite(big)) return 1;
    if (p != k)
      for (j = 0; j < CR_NS; ++j) {
        casadi_real t = a[k * CR_NS + j]; a[k * CR_NS + j] = a[p * CR_NS + j]; a[p * CR_NS + j] = t;
      }
    for (i = k + 1; i < CR_NS; ++i) {
      casadi_real m = a[i * CR_NS + k] / a[k * CR_NS + k];
      a[i * CR_NS + k] = m;
      if (m != 0)
        for (j = k + 1; j < CR_NS; ++j) a[i * CR_NS + j] -= m * a[k * CR_NS + j];
    }
  }
  return 0;
}

/* Solve (LU) x = b in place. */
static void cr_lu_solve(const casadi_real* a, const casadi_int* piv, casadi_real* b) {
  casadi_int i, j;
  for (i = 0; i < CR_NS; ++i) {
    casadi_real t;
    if (piv[i] != i) { t = b[i]; b[i] = b[piv[i]]; b[piv[i]] = t; }
    for (j = 0; j < i; ++j) b[i] -= a[i * CR_NS + j] * b[j];
  }
  for (i = CR_NS - 1; i >= 0; --i) {
    for (j = i + 1; j < CR_NS; ++j) b[i] -= a[i * CR_NS + j] * b[j];
    b[i] /= a[i * CR_NS + i];
  }
}

/* Weighted RMS norm of v with weights wt (non-finite -> inf). */
static casadi_real cr_wrms(const casadi_real* v, const casadi_real* wt) {
  casadi_real acc = 0;
  casadi_int i;
  for (i = 0; i < CR_NS; ++i) { casadi_real r = v[i] / wt[i]; acc += r * r; }
  acc = sqrt(acc / CR_NS);
  return isfinite(acc) ? acc : INFINITY;
}

static int cr_rhs(casadi_real t, const casadi_real* s, const casadi_real* P, casadi_real* f,
                  const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w) {
  arg[0] = &t; arg[1] = s; arg[2] = P;
  res[0] = f;
  return CR(loop_rhs)(arg, res, iw, w, 0) != 0;
}

int CR(loop_run_adaptive)(const casadi_real* ts0, const casadi_real* P, casadi_real log_dt,
                          casadi_int k0, casadi_int n_log, const casadi_real* opts,
                          const casadi_real* breaks, casadi_int n_breaks, casadi_real* h_io,
                          casadi_int* stats, casadi_real* ts_log, casadi_real* y_log,
                          const casadi_real** arg, casadi_real** res, casadi_int* iw,
                          casadi_real* w) {
  /* the tableau: c, the implicit rows, b (= the last row), bhat */
  const casadi_real g = CR_ESD_G;
  const casadi_real c[4] = {0.0, 2.0 * CR_ESD_G, CR_ESD_C3, 1.0};
  const casadi_real a[4][3] = {{0, 0, 0}, {CR_ESD_G, 0, 0}, {CR_ESD_A31, CR_ESD_A32, 0},
                               {CR_ESD_B1, CR_ESD_B2, CR_ESD_B3}};
  const casadi_real d[4] = {CR_ESD_B1 - CR_ESD_BH1, CR_ESD_B2 - CR_ESD_BH2,
                            CR_ESD_B3 - CR_ESD_BH3, CR_ESD_G - CR_ESD_BH4};
  const casadi_real rtol = opts[CR_OPT_RTOL], atol = opts[CR_OPT_ATOL];
  const casadi_real h_max = opts[CR_OPT_HMAX], bound = opts[CR_OPT_BOUND];
  const casadi_real kappa = opts[CR_OPT_KAPPA];
  const casadi_int jac_age_max = (casadi_int)opts[CR_OPT_JAC_AGE];
  const casadi_int maxit = (casadi_int)opts[CR_OPT_MAXIT];
  const int predict = (int)opts[CR_OPT_PREDICT];
  const int early_abort = (int)opts[CR_OPT_ABORT];
  const casadi_real grow = opts[CR_OPT_GROW];
  const casadi_real hold = opts[CR_OPT_HOLD];
  const int log_stops = (int)opts[CR_OPT_LOG_STOPS];
  const casadi_real shrink = opts[CR_OPT_SHRINK];
  const casadi_real max_steps = opts[CR_OPT_MAX_STEPS];  /* step attempts per call */
  casadi_real attempts = 0;
  casadi_real* y = w;
  casadi_real* y_new = y + CR_NS;
  casadi_real* k = y_new + CR_NS;          /* 4 slopes, k + i CR_NS */
  casadi_real* z = k + 4 * CR_NS;
  casadi_real* base = z + CR_NS;
  casadi_real* dz = base + CR_NS;
  casadi_real* fz = dz + CR_NS;
  casadi_real* e = fz + CR_NS;
  casadi_real* wt = e + CR_NS;
  casadi_real* y_out = wt + CR_NS;
  casadi_real* jac = y_out + CR_NS;
  casadi_real* lu = jac + CR_NS * CR_NS;
  casadi_real* sub_w = w + CR_ADA_W;
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  casadi_int* piv;
  casadi_int i, j, m, n_out = 0, next_break = 0;
  casadi_real t = ts0[0], h = h_io[0], hg_lu = 0, eta = 1.0;
  int need_f = 1, need_jac = 1, rejected = 0, restart = 0;
  casadi_int jac_age = 0;
  const casadi_real t_end = (casadi_real)(k0 + n_log) * log_dt;

  CR(loop_run_adaptive_work)(&sz_arg, &sz_res, &sz_iw, &sz_w);
  piv = iw + (sz_iw - CR_NS);
  stats[CR_ST_STATUS] = 0;
  if (!(h > 0) || !(log_dt > 0) || n_log < 0 || !(rtol > 0) || !(atol > 0) || !(h_max > 0)
      || !(kappa > 0) || jac_age_max < 1 || maxit < 1 || !(grow >= 1.2) || !(hold >= 1)
      || !(shrink > 0 && shrink < 1)
      || !(max_steps >= 1) || predict < 0 || predict > 2
      || !((casadi_real)(k0 + 1) * log_dt > ts0[0]))  /* the first sample is ahead */
    return -2;
  for (i = 0; i < CR_NS; ++i) y[i] = ts0[1 + i];
  while (next_break < n_breaks && breaks[next_break] <= t) ++next_break;
  /* a chunk that starts on a breakpoint (the last one ended there) starts afresh too */
  if (next_break > 0 && t - breaks[next_break - 1] <= 1e-12 * (fabs(t) + 1.0)) restart = 1;

  while (n_out < n_log) {
    casadi_real t_stop, h_step, t_new, h_min, t_lim, err;
    int landing, on_break, fail = 0;
    if (++attempts > max_steps) {
      stats[CR_ST_STATUS] = 3; h_io[0] = h; h_io[1] = t; return (int)n_out;
    }
    if (need_jac) {
      arg[0] = &t; arg[1] = y; arg[2] = P;
      res[0] = k; res[1] = jac;
      if (CR(loop_jacobian)(arg, res, iw, sub_w, 0)) return -1;
      stats[CR_ST_JAC]++;
      need_jac = need_f = 0;  /* its sdot is the first slope */
      jac_age = 0;
      hg_lu = 0;
    } else if (need_f) {
      if (cr_rhs(t, y, P, k, arg, res, iw, sub_w)) return -1;
      stats[CR_ST_RHS]++;
      need_f = 0;
    }
    if (restart) {
      /* After a jump of the right-hand side the solution starts a new transient: the
         step is chosen afresh by Hairer, Norsett & Wanner's starting-step estimate
         (I, II.4; p = 2, the order of the controlled embedded solution: the exponent
         1/3 of the step control), never larger than the one the last segment ended
         with.  A slope below the tolerance (nothing moves) or a non-finite estimate
         keeps h. */
      casadi_real d0, d1, d2, h0, h1;
      restart = 0;
      for (i = 0; i < CR_NS; ++i) wt[i] = atol + rtol * fabs(y[i]);
      d0 = cr_wrms(y, wt);
      d1 = cr_wrms(k, wt);
      if (d1 >= 1e-5 && isfinite(d1)) {
        h0 = d0 < 1e-5 ? 1e-6 : 0.01 * d0 / d1;
        if (h0 > h) h0 = h;
        for (i = 0; i < CR_NS; ++i) y_new[i] = y[i] + h0 * k[i];
        if (cr_rhs(t + h0, y_new, P, fz, arg, res, iw, sub_w)) return -1;
        stats[CR_ST_RHS]++;
        for (i = 0; i < CR_NS; ++i) e[i] = (fz[i] - k[i]) / h0;
        d2 = cr_wrms(e, wt);
        if (d2 < d1) d2 = d1;
        h1 = pow(0.01 / d2, 1.0 / 3.0);
        if (h1 > 100 * h0) h1 = 100 * h0;
        if (h1 > 0 && h1 < h) h = h1;  /* (d2 infinite: h1 = 0, h kept) */
      }
    }
    /* where this step must stop: the next breakpoint or the chunk's last sample (or,
       with log_stops, the next sample: no interpolation) */
    t_stop = log_stops ? (casadi_real)(k0 + n_out + 1) * log_dt : t_end;
    on_break = 0;
    if (next_break < n_breaks && breaks[next_break] <= t_stop) {  /* a break on a stop too */
      t_stop = breaks[next_break];
      on_break = 1;
    }
    h_min = 1e-12 * (fabs(t) + 1.0);
    if (h > h_max) h = h_max;
    h_step = h;
    landing = 0;
    /* land on the stop; stretch by up to 10 % rather than leave a sliver (h_max allows
       round-off: a grid of h_max steps lands on its stops) */
    if (t + h_step >= t_stop
        || (t + 1.1 * h_step >= t_stop && t_stop - t <= h_max * (1.0 + 1e-9))) {
      h_step = t_stop - t;
      landing = 1;
    }
    if (!(h_step >= h_min)) {
      if (landing && t_stop - t < h_min) { h_step = t_stop - t; }  /* roundoff sliver */
      else { stats[CR_ST_STATUS] = 2; h_io[0] = h; h_io[1] = t; return (int)n_out; }
    }
    /* A step that ends on a breakpoint sees the right-hand side before the jump. */
    t_lim = (landing && on_break) ? nextafter(t_stop, t) : INFINITY;
    if (g * h_step != hg_lu) {
      const casadi_real hg = g * h_step;
      for (i = 0; i < CR_NS; ++i)
        for (j = 0; j < CR_NS; ++j)
          lu[i * CR_NS + j] = (i == j ? 1.0 : 0.0) - hg * jac[i + j * CR_NS];
      stats[CR_ST_LU]++;
      if (cr_lu(lu, piv)) fail = 1;
      hg_lu = fail ? 0 : hg;
    }
    for (i = 0; i < CR_NS; ++i) wt[i] = atol + rtol * fabs(y[i]);
    /* stages 2..4 */
    for (m = 1; m < 4 && !fail; ++m) {
      const casadi_real hg = g * h_step;
      casadi_real tm = t + c[m] * h_step, nrm_prev = 0;
      casadi_int it;
      int done = 0;
      if (tm > t_lim) tm = t_lim;
      for (i = 0; i < CR_NS; ++i) {
        casadi_real acc = y[i];
        for (j = 0; j < m; ++j) acc += h_step * a[m][j] * k[j * CR_NS + i];
        base[i] = acc;
        /* predictor: the explicit part (0), the previous stage's slope held (1), or
           the slopes of the last two stages extrapolated linearly in c (2) */
        if (predict == 0) z[i] = acc;
        else if (predict == 1 || m < 2) z[i] = acc + hg * k[(m - 1) * CR_NS + i];
        else {
          const casadi_real k1 = k[(m - 1) * CR_NS + i], k0 = k[(m - 2) * CR_NS + i];
          z[i] = acc + hg * (k1 + (k1 - k0) * (c[m] - c[m - 1]) / (c[m - 1] - c[m - 2]));
        }
      }
      for (it = 0; it < maxit; ++it) {
        casadi_real nrm;
        if (cr_rhs(tm, z, P, fz, arg, res, iw, sub_w)) return -1;
        stats[CR_ST_RHS]++;
        for (i = 0; i < CR_NS; ++i) dz[i] = base[i] + hg * fz[i] - z[i];
        cr_lu_solve(lu, piv, dz);
        for (i = 0; i < CR_NS; ++i) z[i] += dz[i];
        nrm = cr_wrms(dz, wt);
        if (!isfinite(nrm)) break;
        /* Hairer's test: the error left after this iteration, theta/(1-theta) |dz| */
        if (it > 0) {
          const casadi_real theta = nrm / nrm_prev;
          if (theta > 0.9) break;
          eta = theta / (1.0 - theta);
          /* Hairer's early exit: the iterations left will not get there at this rate */
          if (early_abort && it + 1 < maxit
              && pow(theta, (double)(maxit - 1 - it)) * eta * nrm > kappa) break;
        }
        if (eta * nrm <= kappa || nrm == 0) { done = 1; break; }
        nrm_prev = nrm;
      }
      if (!done) { fail = 1; break; }
      for (i = 0; i < CR_NS; ++i) k[m * CR_NS + i] = (z[i] - base[i]) / hg;
    }
    if (fail) {
      stats[CR_ST_NEWTON_FAIL]++;
      eta = 1.0;
      if (jac_age > 0) { need_jac = 1; continue; }  /* first try a fresh J */
      h = shrink * h_step;
      rejected = 1;
      if (h < h_min) { stats[CR_ST_STATUS] = 2; h_io[0] = h; h_io[1] = t; return (int)n_out; }
      continue;
    }
    /* y_new = z of the last stage (stiffly accurate); the error, filtered by W^-1 */
    for (i = 0; i < CR_NS; ++i) {
      casadi_real acc = 0;
      y_new[i] = z[i];
      for (j = 0; j < 4; ++j) acc += d[j] * k[j * CR_NS + i];
      e[i] = h_step * acc;
      wt[i] = atol + rtol * fmax(fabs(y[i]), fabs(y_new[i]));
    }
    cr_lu_solve(lu, piv, e);
    err = cr_wrms(e, wt);
    if (!(err <= 1.0)) {
      casadi_real fac = isfinite(err) ? 0.9 * pow(err, -1.0 / 3.0) : 0.2;
      stats[CR_ST_REJECTED]++;
      h = h_step * (fac < 0.2 ? 0.2 : fac);
      rejected = 1;
      if (h < h_min) { stats[CR_ST_STATUS] = 2; h_io[0] = h; h_io[1] = t; return (int)n_out; }
      continue;
    }
    /* accepted */
    stats[CR_ST_ACCEPTED]++;
    t_new = landing ? t_stop : t + h_step;
    {
      const casadi_real* k_end = k + 3 * CR_NS;
      while (n_out < n_log) {
        const casadi_real tk = (casadi_real)(k0 + n_out + 1) * log_dt;
        casadi_real* ts_k = ts_log + n_out * (1 + CR_NS);
        casadi_real* yk = y_log ? y_log + n_out * CR_NY : 0;
        const casadi_real* src = y_new;
        int bad = 0;
        if (tk > t_new) break;
        if (tk < t_new) {  /* cubic Hermite on (y_n, k_1, y_n+1, k_4) */
          const casadi_real s = (tk - t) / h_step, s1 = 1.0 - s;
          const casadi_real h00 = (1.0 + 2.0 * s) * s1 * s1, h10 = s * s1 * s1 * h_step;
          const casadi_real h01 = s * s * (3.0 - 2.0 * s), h11 = -s * s * s1 * h_step;
          for (i = 0; i < CR_NS; ++i)
            y_out[i] = h00 * y[i] + h10 * k[i] + h01 * y_new[i] + h11 * k_end[i];
          src = y_out;
        }
        ts_k[0] = tk;
        for (i = 0; i < CR_NS; ++i) ts_k[1 + i] = src[i];
        if (yk) {  /* y_log NULL: states only */
          bad = cr_outputs(ts_k, P, yk, arg, res, iw, sub_w);
          if (bad < 0) return -1;
        }
        ++n_out;
        for (i = 0; i < CR_NS; ++i)
          if (!isfinite(src[i]) || fabs(src[i]) > bound) bad = 1;
        if (bad) { stats[CR_ST_STATUS] = 1; h_io[0] = h; h_io[1] = t_new; return (int)n_out; }
      }
    }
    /* the next step size: 0.9 err^(-1/3) in [0.2, 5], no growth right after a
       rejection, and no change within [1, hold] (which would cost a factorisation) */
    {
      casadi_real fac = err > 0 ? 0.9 * pow(err, -1.0 / 3.0) : grow;
      if (fac > grow) fac = grow;
      if (fac < 0.2) fac = 0.2;
      if (rejected && fac > 1.0) fac = 1.0;
      if (fac < 1.0 || fac > hold) {
        /* a step clipped to land keeps the size it was proposed with when it could grow */
        const casadi_real h_new = h_step * fac;
        h = (landing && fac >= 1.0 && h_new < h) ? h : h_new;
      } else if (!landing) {
        h = h_step;
      }
    }
    rejected = 0;
    t = t_new;
    for (i = 0; i < CR_NS; ++i) { y[i] = y_new[i]; k[i] = k[3 * CR_NS + i]; }  /* FSAL */
    eta = pow(fmax(eta, 1e-16), 0.8);
    ++jac_age;
    if (landing && on_break) {  /* the right-hand side jumps here: restart */
      need_jac = 1;
      restart = 1;
      while (next_break < n_breaks && breaks[next_break] <= t) ++next_break;
    } else if (jac_age >= jac_age_max) {
      need_jac = 1;
    }
    /* a fresh J also gives a fresh slope; otherwise the FSAL slope is kept */
  }
  h_io[0] = h;
  h_io[1] = t;
  return (int)n_out;
}
