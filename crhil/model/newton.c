/* Damped Newton on Lambda(0) at fixed tau, compiled together with the
 * CasADi-generated model so a whole solve is one call from Python.
 * The Python fallback (crhil/model/compiled.py, _newton_python) mirrors it
 * for machines without a C compiler; keep the two in step. */

#include <math.h>
#include <string.h>

/* compiled.py prepends the generated model and calls.h */

CRHIL_CALL(fj)
CRHIL_CALL(fe)
CRHIL_CALL(lambda_ad)
CRHIL_CALL(shape)
#ifdef CRHIL_FJ_REST
CRHIL_CALL(fj_rest)
#endif

/* Scaled residual norm: moments over the length, so both parts are in N. */
static double scaled_norm(const double *F, double length) {
  double r = 0.0;
  int i;
  for (i = 0; i < 6; ++i) {
    double v = fabs(F[i]) * (i < 3 ? 1.0 / length : 1.0);
    if (!(v == v)) return INFINITY; /* NaN */
    if (v > r) r = v;
  }
  return r;
}

/* In-place LU with partial pivoting of a 6x6 row-major matrix. Returns 0 if
 * singular; sign receives the permutation parity. */
static int lu6(double A[6][6], int piv[6], double *sign) {
  int i, j, k;
  *sign = 1.0;
  for (k = 0; k < 6; ++k) {
    int p = k;
    double best = fabs(A[k][k]);
    for (i = k + 1; i < 6; ++i)
      if (fabs(A[i][k]) > best) best = fabs(A[i][k]), p = i;
    piv[k] = p;
    if (best == 0.0 || !(best == best)) return 0;
    if (p != k) {
      for (j = 0; j < 6; ++j) {
        double t = A[k][j];
        A[k][j] = A[p][j];
        A[p][j] = t;
      }
      *sign = -*sign;
    }
    for (i = k + 1; i < 6; ++i) {
      A[i][k] /= A[k][k];
      for (j = k + 1; j < 6; ++j) A[i][j] -= A[i][k] * A[k][j];
    }
  }
  return 1;
}

static void lu6_solve(double A[6][6], const int piv[6], double b[6]) {
  int i, j;
  for (i = 0; i < 6; ++i) {
    double t = b[piv[i]];
    b[piv[i]] = b[i];
    b[i] = t;
    for (j = 0; j < i; ++j) b[i] -= A[i][j] * b[j];
  }
  for (i = 5; i >= 0; --i) {
    for (j = i + 1; j < 6; ++j) b[i] -= A[i][j] * b[j];
    b[i] /= A[i][i];
  }
}

/* Load a CasADi column-major 6x6 into row-major, scaled so every entry is
 * in consistent units (moments / length). */
static void load_scaled(const double *Jc, double length, double A[6][6]) {
  int i, j;
  for (i = 0; i < 6; ++i)
    for (j = 0; j < 6; ++j) {
      double wi = i < 3 ? 1.0 / length : 1.0, wj = j < 3 ? 1.0 / length : 1.0;
      A[i][j] = Jc[j * 6 + i] * wi / wj;
    }
}

/* Reciprocal 1-norm condition number and determinant sign of scaled J. */
static void conditioning(const double *Jc, double length, double *rcond, double *det_sign) {
  double A[6][6], B[6][6], col[6], sign, norm_a = 0.0, norm_inv = 0.0;
  int piv[6], i, j;
  load_scaled(Jc, length, A);
  for (j = 0; j < 6; ++j) {
    double s = 0.0;
    for (i = 0; i < 6; ++i) s += fabs(A[i][j]);
    if (s > norm_a) norm_a = s;
  }
  memcpy(B, A, sizeof A);
  if (!lu6(B, piv, &sign)) {
    *rcond = 0.0;
    *det_sign = 0.0;
    return;
  }
  for (i = 0; i < 6; ++i) sign *= B[i][i] > 0 ? 1.0 : -1.0;
  *det_sign = sign;
  for (j = 0; j < 6; ++j) {
    double s = 0.0;
    for (i = 0; i < 6; ++i) col[i] = i == j ? 1.0 : 0.0;
    lu6_solve(B, piv, col);
    for (i = 0; i < 6; ++i) s += fabs(col[i]);
    if (s > norm_inv) norm_inv = s;
  }
  *rcond = 1.0 / (norm_a * norm_inv);
}

static int eval_fj(const double *L0, const double *tau, const double *P, double *F, double *J,
                   double *tip, double *clear) {
  const double *arg[3] = {L0, tau, P};
  double *res[4] = {F, J, tip, clear};
  return crhil_call_fj(arg, res);
}

/* fj at L0; at L0 = 0 of a layout without load, its closed form (fj_rest). */
static int eval_fj_at(const double *L0, const double *tau, const double *P, double *F, double *J,
                      double *tip, double *clear) {
#ifdef CRHIL_FJ_REST
  int i, rest = 1;
  for (i = 0; i < 6; ++i) rest = rest && L0[i] == 0.0;
  if (rest) {
    const double *arg[2] = {tau, P};
    double *res[4] = {F, J, tip, clear};
    return crhil_call_fj_rest(arg, res);
  }
#endif
  return eval_fj(L0, tau, P, F, J, tip, clear);
}

static int eval_fe(const double *L0, const double *tau, const double *P, double *F, double *tip,
                   double *clear) {
  const double *arg[3] = {L0, tau, P};
  double *res[3] = {F, tip, clear};
  return crhil_call_fe(arg, res);
}

/* Status codes shared with compiled.py's STATUS_NAMES. */
enum { CONVERGED = 0, MAX_ITER = 1, SINGULAR = 2, STALLED = 3, NON_FINITE = 4 };

/* Quasi-Newton (Broyden) on Lambda(0) at fixed tau.
 *
 * A residual-only evaluation costs a fifth of one with the Jacobian, so
 * the iterations update the Jacobian by Broyden's rank-one formula and only
 * evaluate residuals; the exact Jacobian is evaluated at the start (unless
 * the caller passes a neighbour's, J_guess != NULL), whenever a Broyden step
 * fails to reduce the residual, and always at the solution, where the
 * stability verdict needs it. With quasi = 0 it is plain damped Newton with
 * the exact Jacobian at every iterate. Everything happens in unit-scaled variables
 * (moments / length) so forces and moments weigh alike.
 *
 * guess is lambda (or Lambda(0) when guess_is_L0); lam_ad receives
 * Lambda_ad(tau) so lambda = L0 - lam_ad.
 * info = [iterations, residual, rcond, det_sign, jacobian_evals, residual_evals] */
static int newton(const double *guess, int guess_is_L0, const double *tau, const double *P,
                  int max_iter, double tol, int max_halvings, int quasi, const double *J_guess,
                  double *L0, double *lam_ad, double *F, double *J, double *tip, double *clear,
                  double *info) {
  double length = tau[2], r, A[6][6], LU[6][6], step[6], sign, Lt[6], Ft[6], Jt[36], tipt[12], cleart;
  double d[6];
  int piv[6], it = 0, jac_evals = 0, res_evals = 0, status = MAX_ITER, i, j;
  int exact = 0; /* A is the exact Jacobian at L0 */
  for (i = 0; i < 6; ++i) d[i] = i < 3 ? 1.0 / length : 1.0;
  {
    const double *arg[2] = {tau, P};
    double *res[1] = {lam_ad};
    crhil_call_lambda_ad(arg, res);
  }
  for (i = 0; i < 6; ++i) L0[i] = guess[i] + (guess_is_L0 ? 0.0 : lam_ad[i]);
  if (J_guess) {
    memcpy(J, J_guess, 36 * sizeof(double));
    eval_fe(L0, tau, P, F, tip, clear);
    ++res_evals;
  } else {
    eval_fj_at(L0, tau, P, F, J, tip, clear);
    ++jac_evals;
    exact = 1;
  }
  load_scaled(J, length, A);
  r = scaled_norm(F, length);
  if (!isfinite(r)) status = NON_FINITE;
  while (isfinite(r)) {
    if (r <= tol) {
      if (exact) {
        status = CONVERGED;
        break;
      }
      /* Converged on a Broyden Jacobian: get the exact one here. */
      eval_fj(L0, tau, P, F, J, tip, clear);
      ++jac_evals;
      exact = 1;
      load_scaled(J, length, A);
      r = scaled_norm(F, length);
      continue;
    }
    if (it >= max_iter) {
      status = MAX_ITER;
      break;
    }
    memcpy(LU, A, sizeof A);
    if (!lu6(LU, piv, &sign)) {
      if (!exact) {
        eval_fj(L0, tau, P, F, J, tip, clear);
        ++jac_evals;
        exact = 1;
        load_scaled(J, length, A);
        continue;
      }
      status = SINGULAR;
      break;
    }
    for (i = 0; i < 6; ++i) step[i] = -F[i] * d[i];
    lu6_solve(LU, piv, step); /* scaled step */
    {
      double alpha = 1.0, rt = INFINITY;
      int k, accepted = 0;
      for (k = 0; k <= max_halvings; ++k, alpha *= 0.5) {
        for (i = 0; i < 6; ++i) Lt[i] = L0[i] + alpha * step[i] / d[i];
        if (quasi) {
          eval_fe(Lt, tau, P, Ft, tipt, &cleart);
          ++res_evals;
        } else {
          eval_fj(Lt, tau, P, Ft, Jt, tipt, &cleart);
          ++jac_evals;
        }
        rt = scaled_norm(Ft, length);
        if (isfinite(rt) && (rt <= (1.0 - 1e-4 * alpha) * r || rt <= tol)) {
          accepted = 1;
          break;
        }
        if (!exact) break; /* a Broyden direction that fails: refresh, don't halve */
      }
      ++it;
      if (!accepted) {
        if (!exact) {
          eval_fj(L0, tau, P, F, J, tip, clear);
          ++jac_evals;
          exact = 1;
          load_scaled(J, length, A);
          continue;
        }
        status = STALLED;
        break;
      }
      if (!quasi) {
        memcpy(J, Jt, sizeof Jt);
        load_scaled(J, length, A);
      } else {
        /* Broyden's good update in scaled variables: A += (y - A s) s^T / s^T s */
        double sv[6], yv[6], ss = 0.0;
        for (i = 0; i < 6; ++i) {
          sv[i] = alpha * step[i];
          yv[i] = (Ft[i] - F[i]) * d[i];
          ss += sv[i] * sv[i];
        }
        if (ss > 0.0) {
          for (i = 0; i < 6; ++i) {
            double As = 0.0;
            for (j = 0; j < 6; ++j) As += A[i][j] * sv[j];
            for (j = 0; j < 6; ++j) A[i][j] += (yv[i] - As) * sv[j] / ss;
          }
        }
      }
      exact = !quasi;
      memcpy(L0, Lt, sizeof Lt);
      memcpy(F, Ft, sizeof Ft);
      memcpy(tip, tipt, sizeof tipt);
      *clear = cleart;
      r = rt;
    }
  }
  if (!exact) {
    /* Not converged: report the current (approximate) Jacobian, unscaled. */
    for (i = 0; i < 6; ++i)
      for (j = 0; j < 6; ++j) J[j * 6 + i] = A[i][j] / d[i] * d[j];
  }
  info[0] = it;
  info[1] = r;
  conditioning(J, length, &info[2], &info[3]);
  info[4] = jac_evals;
  info[5] = res_evals;
  return status;
}

/* The ctypes entry point: few arguments, one output block, because every
 * argument ctypes converts costs about a microsecond.
 * in  = [guess (6), tau (3), guess_is_L0, max_iter, tol, max_halvings, quasi]
 * out = [L0 (6), lam_ad (6), F (6), J (36, column-major), tip (12), clear, info (6), status]
 * shape_out, when not NULL: shape's output at a converged, collision-free solution (the same
 * call on the same L0, tau and P as a separate shape call would make), so a
 * caller that reads every solution's backbone (the planner's continuation)
 * makes one call per point instead of two. */
int crhil_newton(const double *in, const double *P, const double *J_guess, double *out, double *shape_out) {
  int status = newton(in, (int)in[9], in + 6, P, (int)in[10], in[11], (int)in[12], (int)in[13],
                      J_guess, out, out + 6, out + 12, out + 18, out + 54, out + 66, out + 67);
  out[73] = status;
  if (shape_out && status == CONVERGED && out[66] > 0.0) { /* a rod through a solid is refused unread */
    const double *arg[3] = {out, in + 6, P};
    double *res[1] = {shape_out};
    crhil_call_shape(arg, res);
  }
  return status;
}
