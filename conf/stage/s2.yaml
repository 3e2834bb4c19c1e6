# Stage 2 (paper Eq. 5): full annotations, adds the object and mask terms; starts from stage 1.
name: s2
number: 2
