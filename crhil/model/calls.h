/* A fixed-signature entry point per CasADi function, callable from ctypes:
 * crhil_call_<name>(inputs, outputs) with work arrays on the stack. */

#define CRHIL_CALL(fn)                                                         \
  int crhil_call_##fn(const double **arg, double **res) {                      \
    casadi_int n_arg, n_res, n_iw, n_w, i;                                     \
    fn##_work(&n_arg, &n_res, &n_iw, &n_w);                                    \
    const double *a[n_arg + 1];                                                \
    double *r[n_res + 1];                                                      \
    casadi_int iw[n_iw + 1];                                                   \
    double w[n_w + 1];                                                         \
    for (i = 0; i < n_arg; ++i) a[i] = i < fn##_n_in() ? arg[i] : 0;           \
    for (i = 0; i < n_res; ++i) r[i] = i < fn##_n_out() ? res[i] : 0;          \
    return fn(a, r, iw, w, 0);                                                 \
  }
