cmake_minimum_required(VERSION 3.18)
project(afmsim_probe LANGUAGES C)

# The plugin is compiled against the headers and libmujoco.so of the mujoco
# wheels (mujoco-core) installed in the build environment.
find_package(Python COMPONENTS Interpreter REQUIRED)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
    "import glob, os, mujoco; d = os.path.dirname(mujoco.__file__); print(d); print(sorted(glob.glob(os.path.join(d, 'libmujoco.so.*')))[-1])"
  OUTPUT_VARIABLE _mj_out OUTPUT_STRIP_TRAILING_WHITESPACE
  RESULT_VARIABLE _mj_rc)
if(NOT _mj_rc EQUAL 0)
  message(FATAL_ERROR "afmsim: cannot import mujoco with ${Python_EXECUTABLE}; install mujoco 4.0.x first")
endif()
string(REPLACE "\n" ";" _mj_list "${_mj_out}")
list(GET _mj_list 0 MUJOCO_DIR)
list(GET _mj_list 1 MUJOCO_LIBRARY)
message(STATUS "afmsim: MuJoCo at ${MUJOCO_DIR}, library ${MUJOCO_LIBRARY}")

if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

add_library(afmsim_probe SHARED afmsim/csrc/afm_physics.c afmsim/csrc/afm_plugin.c)
target_include_directories(afmsim_probe PRIVATE "${MUJOCO_DIR}/include" afmsim/csrc)
target_link_libraries(afmsim_probe PRIVATE "${MUJOCO_LIBRARY}" m)
# no -ffast-math: results must be bit-reproducible and IEEE exact (-fno-math-errno
# only lets sqrt be inlined; it changes no result)
target_compile_options(afmsim_probe PRIVATE -O3 -fno-math-errno -Wall -Wextra -Wno-unused-parameter -std=c11)
set_target_properties(afmsim_probe PROPERTIES
  C_VISIBILITY_PRESET default
  INTERPROCEDURAL_OPTIMIZATION TRUE
  # libmujoco is found next to the installed afmsim package (site-packages/mujoco)
  INSTALL_RPATH "$ORIGIN/../mujoco"
  BUILD_RPATH "${MUJOCO_DIR}")

# the controllers: plain C, no MuJoCo (also for the controller FMU)
add_library(afmsim_control SHARED afmsim/csrc/afm_control.c)
target_compile_options(afmsim_control PRIVATE -O3 -fno-math-errno -Wall -Wextra -std=c11)

# the wheel: the libraries next to the Python package, and the default model with it
install(TARGETS afmsim_probe afmsim_control LIBRARY DESTINATION afmsim)
install(FILES models/afm.xml models/grating_3um.bin DESTINATION afmsim/models)
