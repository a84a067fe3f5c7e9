// Makes the operator library importable as the Python module
// msfnet_caffe._C: importing it loads the shared library, whose static
// initialisers register the operators. The module itself has no functions.
// Built by setup.py only; the CMake library is loaded with
// torch.ops.load_library instead.
#include <Python.h>

extern "C" PyObject* PyInit__C(void) {
  static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module);
}
