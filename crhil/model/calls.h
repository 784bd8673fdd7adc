/* A fixed-signature entry point per CasADi function, callable from ctypes:
 * crhil_call_<name>(inputs, outputs) with work arrays on the stack, and
 * crhil_block_<name>(block) on one array of inputs and outputs. */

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
  }                                                                            \
  /* The same call on one block: the inputs, then the outputs, each dense  */  \
  /* and column-major, back to back (compiled.py's _CallPlan): Python     */  \
  /* passes one address and builds no pointer tables.                      */  \
  int crhil_block_##fn(double *block) {                                        \
    casadi_int n_in = fn##_n_in(), n_out = fn##_n_out(), i;                    \
    const double *a[n_in + 1];                                                 \
    double *r[n_out + 1];                                                      \
    for (i = 0; i < n_in; ++i) {                                               \
      const casadi_int *sp = fn##_sparsity_in(i);                              \
      a[i] = block;                                                            \
      block += sp[0] * sp[1];                                                  \
    }                                                                          \
    for (i = 0; i < n_out; ++i) {                                              \
      const casadi_int *sp = fn##_sparsity_out(i);                             \
      r[i] = block;                                                            \
      block += sp[0] * sp[1];                                                  \
    }                                                                          \
    return crhil_call_##fn(a, r);                                              \
  }
