/* A minimal FMI 2.0 co-simulation host for tests/test_fmu.py: two instances of one FMU
 * stepped side by side, counting what they allocate through the callbacks.
 *
 *   fmi2_host LIBRARY GUID VR_TIP_X VR_FORCE_X VR_KD4 N_STEPS H
 *
 * prints "a <tip_x> <force_x>" and "b ..." after N_STEPS steps of H (b with Kd_4 = 40),
 * and exits non-zero if an instance allocates after initialisation or leaks. */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>

#include "fmi2FunctionTypes.h"

static long n_alloc = 0, n_free = 0;

static void* alloc(size_t n, size_t size) {
  ++n_alloc;
  return calloc(n, size);
}

static void release(void* p) {
  if (p != NULL) ++n_free;
  free(p);
}

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
  va_list ap;
  (void)env;
  (void)category;
  va_start(ap, message);
  fprintf(stderr, "[%s %d] ", name, (int)status);
  vfprintf(stderr, message, ap);
  fprintf(stderr, "\n");
  va_end(ap);
}

#define LOAD(T, name)                                  \
  T name = (T)dlsym(lib, #name);                       \
  if (name == NULL) {                                  \
    fprintf(stderr, "missing symbol %s\n", #name);     \
    return 2;                                          \
  }

int main(int argc, char** argv) {
  void* lib;
  fmi2CallbackFunctions cb = {logger, alloc, release, NULL, NULL};
  fmi2Component c[2];
  fmi2ValueReference out[2], kd4;
  fmi2Real y[2], v40 = 40.0, h;
  long n_steps, k, allocated;
  int i;
  if (argc != 8) {
    fprintf(stderr, "usage: fmi2_host LIBRARY GUID VR_TIP_X VR_FORCE_X VR_KD4 N_STEPS H\n");
    return 2;
  }
  lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
  if (lib == NULL) {
    fprintf(stderr, "%s\n", dlerror());
    return 2;
  }
  {
    LOAD(fmi2InstantiateTYPE*, fmi2Instantiate)
    LOAD(fmi2SetupExperimentTYPE*, fmi2SetupExperiment)
    LOAD(fmi2EnterInitializationModeTYPE*, fmi2EnterInitializationMode)
    LOAD(fmi2ExitInitializationModeTYPE*, fmi2ExitInitializationMode)
    LOAD(fmi2SetRealTYPE*, fmi2SetReal)
    LOAD(fmi2GetRealTYPE*, fmi2GetReal)
    LOAD(fmi2DoStepTYPE*, fmi2DoStep)
    LOAD(fmi2TerminateTYPE*, fmi2Terminate)
    LOAD(fmi2FreeInstanceTYPE*, fmi2FreeInstance)
    out[0] = (fmi2ValueReference)atol(argv[3]);
    out[1] = (fmi2ValueReference)atol(argv[4]);
    kd4 = (fmi2ValueReference)atol(argv[5]);
    n_steps = atol(argv[6]);
    h = atof(argv[7]);
    for (i = 0; i < 2; ++i) {
      c[i] = fmi2Instantiate(i ? "b" : "a", fmi2CoSimulation, argv[2], "", &cb, fmi2False,
                             fmi2False);
      if (c[i] == NULL) return 1;
      if (fmi2SetupExperiment(c[i], fmi2False, 0.0, 0.0, fmi2False, 0.0) != fmi2OK) return 1;
      if (fmi2EnterInitializationMode(c[i]) != fmi2OK) return 1;
    }
    if (fmi2SetReal(c[1], &kd4, 1, &v40) != fmi2OK) return 1;
    for (i = 0; i < 2; ++i)
      if (fmi2ExitInitializationMode(c[i]) != fmi2OK) return 1;
    allocated = n_alloc;
    for (k = 0; k < n_steps; ++k)
      for (i = 0; i < 2; ++i) {
        if (fmi2DoStep(c[i], (double)k * h, h, fmi2True) != fmi2OK) return 1;
        if (fmi2GetReal(c[i], out, 2, y) != fmi2OK) return 1;
      }
    if (n_alloc != allocated) {
      fprintf(stderr, "allocated %ld times while stepping\n", n_alloc - allocated);
      return 1;
    }
    for (i = 0; i < 2; ++i) {
      if (fmi2GetReal(c[i], out, 2, y) != fmi2OK) return 1;
      printf("%s %.17g %.17g\n", i ? "b" : "a", y[0], y[1]);
      fmi2Terminate(c[i]);
      fmi2FreeInstance(c[i]);
    }
  }
  printf("allocations %ld frees %ld\n", n_alloc, n_free);
  dlclose(lib);
  return n_alloc == n_free ? 0 : 1;
}
