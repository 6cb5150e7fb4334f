/* solve_one: one pose solved with an exported dcmik model, in C (dcmik_cli/kernels/dcmik.h).
 *
 *   dcmik export --model model.pt --out model.safetensors
 *   python -m dcmik_cli.kernels.fastkin          # builds the plain library; its folder:
 *   LIB=$(python -c 'from dcmik_cli.kernels import fastkin; print(fastkin.plain_folder())')
 *   cc -I dcmik_cli/kernels examples/solve_one.c -L "$LIB" -ldcmik_fastkin -Wl,-rpath,"$LIB" -o solve_one
 *   ./solve_one model.safetensors 0.4 0.1 0.5 1 0 0 0   # x y z (metres) qx qy qz qw
 *
 * Prints the joints (radians; metres for prismatic joints), the pose they reach and the errors. */
#include <stdio.h>
#include <stdlib.h>

#include "dcmik.h"

int main(int argc, char** argv) {
  if (argc != 9) {
    fprintf(stderr, "usage: %s MODEL.safetensors X Y Z QX QY QZ QW\n", argv[0]);
    return 2;
  }
  double pose[7], achieved[7], pos_err, rot_err;
  for (int k = 0; k < 7; ++k) {
    char* end;
    pose[k] = strtod(argv[2 + k], &end);
    if (end == argv[2 + k] || *end) {
      fprintf(stderr, "not a number: %s\n", argv[2 + k]);
      return 2;
    }
  }
  char err[512];
  dcmik_model* model = dcmik_model_open(argv[1], err, sizeof err);
  if (!model) {
    fprintf(stderr, "%s\n", err);
    return 2;
  }
  const int64_t dof = dcmik_model_dof(model);
  double* q = malloc(sizeof(double) * (size_t)dof);
  const int64_t rc = q ? dcmik_model_solve(model, pose, NULL, q, achieved, &pos_err, &rot_err) : 2;
  if (rc == 0) {
    printf("q");
    for (int64_t j = 0; j < dof; ++j) printf(" %.17g", q[j]);
    printf("\nachieved");
    for (int k = 0; k < 7; ++k) printf(" %.17g", achieved[k]);
    printf("\npos_err_m %.17g\nrot_err_rad %.17g\n", pos_err, rot_err);
  } else {
    fprintf(stderr, "%s\n", rc == 1 ? "the pose was refused: not finite, beyond the reach" : "bad arguments");
  }
  free(q);
  dcmik_model_close(model);
  return rc == 0 ? 0 : 1;
}
